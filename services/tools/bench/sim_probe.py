"""The real ``clarkeflow sim`` with a latency probe inside its process (benchmarks only).

    python -m services.tools.bench.sim_probe --probe-out FILE -- <clarkeflow sim arguments>

Runs ``services.sim.main`` unchanged except that its ``Sim`` class is a subclass that records,
with ``time.perf_counter_ns`` in the sim's own loop:

- when each tick is published (just before ``publish_tick`` stamps and puts ``joints/measured``),
- when each segment's joint command for a tick arrived (``Input.received_at``: when the sim's loop
  took it from Zenoh) and when the loop took it into the plant (``take_command``, after decoding
  and validation),

and the ``stamp_ns`` of each applied command (the controller's wall clock at publish), which splits
the latency into sim -> encoder -> controller publish and controller -> sim (one clock: one host);
and, when the run ends (``--max-ticks``), writes ``FILE`` (JSON): per-tick publish times, per-command
latencies and the sim's missed-deadline count. It writes ``FILE.started`` when tick 0 goes out.
The probe costs two ``perf_counter_ns`` calls and a list append per tick and per command.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from services import sim as sim_service


class ProbedSim(sim_service.Sim):
    """``services.sim.Sim`` plus timing; behaviour (and every output) unchanged."""

    probe_out: Path | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.probe_pub_ns: list[int] = []              # index = tick
        self.probe_pub_wall_ns: list[int] = []         # the same instant on the wall clock
        self.probe_cmd: list[tuple[int, int, int, int, int]] = []  # (tick, segment, ns taken, ns arrived,
        #                                                             controller's stamp_ns, wall clock)

    def publish_tick(self) -> None:
        t = time.perf_counter_ns()
        if self.tick == len(self.probe_pub_ns):
            self.probe_pub_ns.append(t)
            self.probe_pub_wall_ns.append(time.time_ns())
            if self.tick == 0 and self.probe_out is not None:
                Path(f"{self.probe_out}.started").write_text(str(time.time_ns()))
        super().publish_tick()

    def take_command(self, joints, key: str, at: float) -> None:
        now = time.perf_counter_ns()
        k = self.segment_of(key)  # the sim's own map of its command keys (no key parsing)
        before = self.plant.command_seq[k] if k is not None and 0 <= k < self.K else None
        super().take_command(joints, key, at)
        if before is not None and self.plant.command_seq[k] != before:
            self.probe_cmd.append((joints.seq, k, now, int(at * 1e9) if at else now, joints.stamp_ns))

    def run(self) -> None:
        super().run()
        end = time.perf_counter_ns()
        if self.probe_out is None:
            return
        result = {
            "segments": self.K, "dt": self.dt, "lockstep": self.lockstep, "ticks": self.tick,
            "missed": self.node.missed, "end_ns": end, "pub_ns": self.probe_pub_ns,
            "pub_wall_ns": self.probe_pub_wall_ns,
            "commands": self.probe_cmd,
            "steal": self.steal.figures() if self.steal.windows else None,
        }
        tmp = Path(f"{self.probe_out}.tmp")
        tmp.write_text(json.dumps(result))
        tmp.replace(self.probe_out)


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] != "--probe-out":
        print("usage: python -m services.tools.bench.sim_probe --probe-out FILE [--] <sim arguments>", file=sys.stderr)
        return 2
    from services.tools.bench.experiment import apply_from_env
    apply_from_env()  # A/B patches (BENCH_PATCHES), none in clarkeflow bench
    ProbedSim.probe_out = Path(argv[1])
    rest = argv[2:]
    if rest and rest[0] == "--":
        rest = rest[1:]
    sim_service.Sim = ProbedSim  # services.sim.main builds its loop through this module name
    return sim_service.main(rest, prog="clarkeflow sim (probed)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
