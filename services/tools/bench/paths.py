"""User-space instructions per call of each piece of a tick's path, counted in this process.

    python -m services.tools.bench.paths [--calls 20000] [--json]

Developer tool, not part of ``clarkeflow bench``. :mod:`services.tools.bench.instructions` counts
whole processes of a running chain; this counts one piece at a time (a decode, an input's take of
a real Zenoh sample, a core's step, a publish), called in a loop on this thread with the CPU's
instruction counter read around it (``perf_event_open``, user space only, this thread only). A
count does not depend on the host's load or on cache state, so two checkouts compare piece by
piece: run it in each (``PYTHONPATH=<checkout> python <this file>``; the pieces come from the
checkout on the path). The loop's own cost (an empty call) is subtracted. Results:
`docs/realtime-chain.md`.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import struct
import sys
import time
from typing import Callable

_SYS_PERF_EVENT_OPEN = 298  # x86_64
_PERF_TYPE_HARDWARE, _PERF_COUNT_HW_INSTRUCTIONS = 0, 1
_EXCLUDE_KERNEL, _EXCLUDE_HV = 1 << 5, 1 << 6


class _Attr(ctypes.Structure):
    """The head of ``struct perf_event_attr`` (the kernel accepts a shorter, older size)."""

    _fields_ = [("type", ctypes.c_uint32), ("size", ctypes.c_uint32), ("config", ctypes.c_uint64),
                ("sample_period", ctypes.c_uint64), ("sample_type", ctypes.c_uint64),
                ("read_format", ctypes.c_uint64), ("flags", ctypes.c_uint64),
                ("wakeup_events", ctypes.c_uint32), ("bp_type", ctypes.c_uint32),
                ("config1", ctypes.c_uint64), ("config2", ctypes.c_uint64)]


class ThreadInstructions:
    """This thread's user-space instruction counter (raises OSError where the kernel refuses it)."""

    def __init__(self) -> None:
        if os.uname().machine != "x86_64":
            raise OSError(f"perf_event_open is wired for x86_64 here, not {os.uname().machine}")
        attr = _Attr(type=_PERF_TYPE_HARDWARE, size=ctypes.sizeof(_Attr), config=_PERF_COUNT_HW_INSTRUCTIONS,
                     flags=_EXCLUDE_KERNEL | _EXCLUDE_HV)
        libc = ctypes.CDLL(None, use_errno=True)
        fd = libc.syscall(_SYS_PERF_EVENT_OPEN, ctypes.byref(attr), 0, -1, -1, 0)
        if fd < 0:
            raise OSError(ctypes.get_errno(), "perf_event_open (instructions, this thread)")
        self._fd = fd

    def read(self) -> int:
        return struct.unpack("Q", os.read(self._fd, 8))[0]

    def per_call(self, fn: Callable[[], object], calls: int, warmup: int = 500) -> float:
        """Instructions per call of ``fn()`` (the loop's cost, measured on an empty call, subtracted)."""
        def nothing() -> None:
            pass
        for _ in range(warmup):
            fn()
        a = self.read()
        for _ in range(calls):
            nothing()
        empty = self.read() - a
        a = self.read()
        for _ in range(calls):
            fn()
        return (self.read() - a - empty) / calls

    def close(self) -> None:
        os.close(self._fd)


def pieces() -> tuple[dict[str, Callable[[], object]], Callable[[], None]]:
    """The pieces to count (name -> call) on a robot of the demo's config, and how to close them."""
    import numpy as np

    from common.runtime.node import Node
    from common.runtime.publisher import Publisher
    from common.wire import messages as msg
    from common.wire.config import BusSettings, default_config_path, load_config
    from services.controller import ControllerCore
    from services.encoder import MeasuredEncoder
    from services.sim import Sim
    from services.trajectory import TrajectoryCore
    from common.trajectory import PointToPoint

    config = load_config(default_config_path())
    node = Node("sim", BusSettings(mode="peer", connect=(), robot="bench-paths"), handle_signals=False,
                watch_peers=False)
    layout = config.segments[0].layout()
    q = layout.decode_one((0.001, 0.0002))
    joints = msg.Joints(seq=5, t=0.05, stamp_ns=1, q=q)
    clarke = msg.Clarke(seq=5, t=0.05, stamp_ns=1, rho=(0.001, 0.0002))
    setpoint = msg.Setpoint(seq=5, t=0.05, stamp_ns=1, rho=(0.001, 0.0002), rho_dot=(0.001, 0.0), rho_ddot=(0.0, 0.0))
    tick = msg.Tick(seq=5, t=0.05, stamp_ns=1, dt=config.sim.dt, lockstep=True)
    payloads = {m.TYPE: msg.encode(m) for m in (joints, clarke, setpoint, tick)}

    core = ControllerCore(config, 0)
    core.add_setpoint(setpoint)
    rho_m = np.array([0.00099, 0.00021])
    core.command(5, 0.05, rho_m, 1.0)
    extras = core.command_extras()
    encoder = MeasuredEncoder(layout)
    trajectory = TrajectoryCore(config)
    trajectory.trajs = [PointToPoint([0.0, 0.0], [0.004, -0.002], 3.0) for _ in range(config.K)]

    sim = Sim(node, config, lockstep=True)
    commands = [(msg.Joints(seq=0, t=0.0, stamp_ns=1, q=lay.decode_one((0.001, 0.0))),
                 node.keys.joints_command(k)) for k, lay in enumerate(config.layouts())]

    def take_commands() -> None:
        sim.plant.command_seq[:] = [-1] * config.K
        for command, key in commands:
            sim.take_command(command, key, 1.0)

    def sim_step() -> None:
        sim.step()
        sim.tick -= 1

    # a real sample through a real input (the owner rule on), its handler doing nothing
    inp = node.subscribe(node.keys.measured(0), msg.Clarke, lambda m, key: None)
    Publisher(node, node.keys.measured(0), msg.Clarke, realtime=True, latched=False).put(clarke)
    deadline = time.monotonic() + 2.0
    while (sample := inp._sub.try_recv()) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    if sample is None:
        node.close()
        raise RuntimeError("no sample came back through the session (loopback)")
    out = node.publisher(node.keys.command(0), msg.Clarke)

    calls = {
        "decode Joints (n = 5)": lambda: msg.decode(msg.Joints, payloads["Joints"]),
        "decode Clarke": lambda: msg.decode(msg.Clarke, payloads["Clarke"]),
        "decode Setpoint": lambda: msg.decode(msg.Setpoint, payloads["Setpoint"]),
        "decode Tick": lambda: msg.decode(msg.Tick, payloads["Tick"]),
        "Clarke(...)": lambda: msg.Clarke(seq=5, t=0.05, stamp_ns=1, rho=(0.001, 0.0002)),
        "encode Joints (n = 5)": lambda: msg.encode(joints),
        "encode Setpoint": lambda: msg.encode(setpoint),
        "encode Clarke + the controller's extras": lambda: msg.encode(clarke, extras),
        "Input: take a Clarke sample (decode, owner rule)": lambda: inp._take(sample),
        "Publisher.put(Clarke)": lambda: out.put(clarke),
        "ControllerCore.command": lambda: core.command(5, 0.05, rho_m, 1.0),
        "ControllerCore.command_extras": core.command_extras,
        "MeasuredEncoder.step": lambda: encoder.step(joints),
        "TrajectoryCore.setpoints_at (4 segments)": lambda: trajectory.setpoints_at(1.0),
        "Sim.take_command x 4": take_commands,
        "Sim.publish_tick (4 segments)": sim.publish_tick,
        "Sim.step (4 segments)": sim_step,
        "Node.spin(0), nothing queued": lambda: node.spin(0),
    }
    return calls, node.close


def run(calls: int) -> dict[str, float]:
    """{piece: thousands of user-space instructions per call}."""
    counter = ThreadInstructions()
    named, close = pieces()
    try:
        return {name: round(counter.per_call(fn, calls) / 1e3, 2) for name, fn in named.items()}
    finally:
        close()
        counter.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.paths", description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=20000, help="calls per piece (default 20000)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    args = p.parse_args(argv)
    try:
        figures = run(args.calls)
    except OSError as e:
        print(f"cannot count instructions here: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(figures))
    else:
        for name, k in figures.items():
            print(f"{k:9.1f}  {name}")
        print("(thousands of user-space instructions per call)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
