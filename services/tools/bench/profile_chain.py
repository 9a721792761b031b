"""Profile the services of a lockstep run with py-spy (a developer tool, not part of the report).

    .venv/bin/pip install py-spy          # not a dependency of clarkeflow
    python -m services.tools.bench.profile_chain [--segments 4] [--n 5] [--ticks 4000] [--seconds 8] [--out DIR]

Starts the chain of :mod:`services.tools.bench.chain` in lockstep, attaches ``py-spy record`` (raw
collapsed stacks, on-CPU samples only, GIL-holding or not) to the sim, encoder 0, controller 0,
the trajectory generator and the planner for ``--seconds`` (``--gil``: only the thread holding the
GIL, i.e. Python work; without it waiting threads can show up as busy in ``Condition.wait``), and prints per process the functions
with the largest self and inclusive sample share. The collapsed stacks stay in ``DIR`` (feed them
to a flame-graph tool if you like).
"""

from __future__ import annotations

import argparse
import collections
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from services.tools.bench.chain import run_chain
from services.tools.bench.system import config_copy

TARGETS = ("sim", "encoder/0", "controller/0", "trajectory", "planner")


def _function(frame: str) -> str:
    """``name (file:line)`` -> ``name (file)``: one entry per function, not per line."""
    name, sep, where = frame.partition(" (")
    return f"{name} ({where.split(':')[0].rstrip(')')})" if sep else frame


def top_functions(collapsed: Path, limit: int = 12) -> tuple[int, list[tuple[str, float]], list[tuple[str, float]]]:
    """(samples, [(function, self %)], [(function, inclusive %)]) from py-spy's raw output."""
    own: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    for line in collapsed.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        c = int(count)
        total += c
        frames = [_function(f) for f in stack.split(";")]
        own[frames[-1]] += c
        for f in set(frames):
            incl[f] += c
    if not total:
        return 0, [], []
    pct = lambda items: [(f, round(100.0 * c / total, 1)) for f, c in items]  # noqa: E731
    return total, pct(own.most_common(limit)), pct(incl.most_common(limit))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.profile_chain", description=__doc__.splitlines()[0])
    p.add_argument("--segments", type=int, default=4)
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--ticks", type=int, default=4000)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--rate", type=int, default=50, help="py-spy samples per second")
    p.add_argument("--native", action="store_true", help="also sample native (Rust/C) frames (pauses the process)")
    p.add_argument("--gil", action="store_true", help="only samples of the thread holding the GIL (Python work)")
    p.add_argument("--out", help="directory for the collapsed stacks (default: a temp dir)")
    args = p.parse_args(argv)
    if shutil.which("py-spy") is None and not (Path(sys.executable).parent / "py-spy").exists():
        print("py-spy is not installed (pip install py-spy)", file=sys.stderr)
        return 2
    pyspy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    flags = (["--native"] if args.native else ["--nonblocking"]) + (["--gil"] if args.gil else [])
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-profile-"))
    out.mkdir(parents=True, exist_ok=True)
    cfg = config_copy(out, "profile", robot={"segments": args.segments, "n": args.n})

    spied: list[tuple[str, Path, subprocess.Popen]] = []

    def attach(pids: dict[str, int]) -> None:
        for name in TARGETS:
            if name in pids:
                dest = out / f"{name.replace('/', '-')}.txt"
                spied.append((name, dest, subprocess.Popen(
                    [pyspy, "record", "--pid", str(pids[name]), "--duration", str(int(args.seconds)),
                     "--rate", str(args.rate), "--format", "raw", "--output", str(dest), *flags],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)))

    run = run_chain(cfg, out / "chain", lockstep=True, max_ticks=args.ticks, run_timeout_s=600, on_start=attach)
    for _, _, proc in spied:
        proc.wait(30)
    print(f"lockstep {args.segments} x n={args.n}: {run.ticks_per_s(run.warmup()):.0f} ticks/s, "
          f"CPU ms/tick {run.cpu_ms_per_tick()}")
    for name, dest, _ in spied:
        if not dest.exists():
            print(f"\n{name}: no samples")
            continue
        total, own, incl = top_functions(dest)
        print(f"\n== {name}: {total} samples\n  self:")
        for f, pc in own:
            print(f"    {pc:5.1f}%  {f}")
        print("  inclusive:")
        for f, pc in incl:
            print(f"    {pc:5.1f}%  {f}")
    print(f"\ncollapsed stacks: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
