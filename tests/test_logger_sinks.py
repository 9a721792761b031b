"""New parts of a recording get the blueprint without leaking memory (services.logger.sinks).

Each variant runs in a fresh process: a recording gets a new file sink (a new part), with
the default blueprint, through :class:`BlueprintSinks` and through rerun's own
``set_sinks(default_blueprint=...)``, 60 times; the resident memory per part is the least-squares slope
over parts 20-59 (the first 20 warm up: about 10 MiB either way), and every part read back must hold
the blueprint.
"""

import json
import subprocess
import sys
import textwrap

PROBE = textwrap.dedent('''
    import json, os, sys, tempfile
    import rerun as rr
    from rerun.chunk import RrdReader
    from common.wire.config import load_config
    from services.logger.blueprint import blueprint
    from services.logger.sinks import BlueprintSinks
    from services.tools.bench.soak import rss_mib

    config = load_config("deploy/demo.toml")
    rec = rr.RecordingStream("clarkeflow", recording_id="sinks-test")
    ours = sys.argv[1] == "ours"
    setter = BlueprintSinks(rec, blueprint(config, "demo"), "clarkeflow")
    d = tempfile.mkdtemp()
    rss = {}
    for i in range(60):
        sink = rr.FileSink(f"{d}/part{i}.rrd")
        if ours:
            setter.set(sink)
        else:
            rec.set_sinks(sink, default_blueprint=blueprint(config, "demo"))
        rec.log("x", rr.Scalars([float(i)]))
        rec.flush(timeout_sec=5.0)
        rss[i] = rss_mib(os.getpid())
    rec.disconnect()
    with_blueprint = [i for i in (0, 1, 59) if RrdReader(f"{d}/part{i}.rrd").blueprints()]
    parts = list(range(20, 60))
    mean_x, mean_y = sum(parts) / len(parts), sum(rss[i] for i in parts) / len(parts)
    slope = (sum((i - mean_x) * (rss[i] - mean_y) for i in parts) / sum((i - mean_x) ** 2 for i in parts))
    print(json.dumps({"mib_per_part": slope, "with_blueprint": with_blueprint}))
''')


def probe(variant: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, variant], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_new_parts_get_the_blueprint_and_memory_stays_flat():
    ours, rerun_own = probe("ours"), probe("rerun")
    print(f"resident memory per new part (slope over parts 20-59): BlueprintSinks {ours['mib_per_part']:.2f} MiB, "
          f"rerun's set_sinks(default_blueprint=...) {rerun_own['mib_per_part']:.2f} MiB")
    assert ours["with_blueprint"] == [0, 1, 59] == rerun_own["with_blueprint"]
    assert ours["mib_per_part"] < 0.5, ours  # a jump of the allocator's of a few MiB moves it by ~0.2
    # the leak the workaround exists for; if a rerun-sdk release fixes it, drop services.logger.sinks
    assert rerun_own["mib_per_part"] > 1.5, rerun_own
