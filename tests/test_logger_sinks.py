"""New parts of a recording get the blueprint without leaking memory (services.logger.sinks).

Each variant runs in a fresh process: a recording gets a new file sink (a new part), with
the default blueprint, through :class:`BlueprintSinks` and through rerun's own
``set_sinks(default_blueprint=...)``, 40 times; the resident memory parts 20-39 add is compared (the
first 20 parts warm up: about 10 MiB either way), and every part read back must hold the blueprint.
"""

import json
import subprocess
import sys
import textwrap

PROBE = textwrap.dedent('''
    import json, sys, tempfile
    import rerun as rr
    from rerun.chunk import RrdReader
    from common.wire.config import load_config
    from services.logger.blueprint import blueprint
    from services.logger.sinks import BlueprintSinks

    def rss_mib():
        for line in open("/proc/self/status"):
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024

    config = load_config("deploy/demo.toml")
    rec = rr.RecordingStream("clarkeflow", recording_id="sinks-test")
    ours = sys.argv[1] == "ours"
    setter = BlueprintSinks(rec, blueprint(config, "demo"), "clarkeflow")
    d = tempfile.mkdtemp()
    rss = {}
    for i in range(40):
        sink = rr.FileSink(f"{d}/part{i}.rrd")
        if ours:
            setter.set(sink)
        else:
            rec.set_sinks(sink, default_blueprint=blueprint(config, "demo"))
        rec.log("x", rr.Scalars([float(i)]))
        rec.flush(timeout_sec=5.0)
        rss[i] = rss_mib()
    rec.disconnect()
    with_blueprint = [i for i in (0, 1, 39) if RrdReader(f"{d}/part{i}.rrd").blueprints()]
    print(json.dumps({"growth_mib": rss[39] - rss[19], "with_blueprint": with_blueprint}))
''')


def probe(variant: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, variant], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_new_parts_get_the_blueprint_and_memory_stays_flat():
    ours, rerun_own = probe("ours"), probe("rerun")
    print(f"memory of 20 new parts: BlueprintSinks {ours['growth_mib']:.1f} MiB, "
          f"rerun's set_sinks(default_blueprint=...) {rerun_own['growth_mib']:.1f} MiB")
    assert ours["with_blueprint"] == [0, 1, 39] == rerun_own["with_blueprint"]
    assert ours["growth_mib"] < 4.0, ours
    # the leak the workaround exists for; if a rerun-sdk release fixes it, drop services.logger.sinks
    assert rerun_own["growth_mib"] > 4 * max(ours["growth_mib"], 1.0), rerun_own
