"""Paired A/B of two checkouts: both chains run realtime at the same time, on the same cores.

    python -m services.tools.bench.paired A_DIR B_DIR [--pairs 4] [--seconds 20] [--segments 4] [--n 5] [--lockstep] [--same-order]

Developer tool, not part of ``clarkeflow bench``. This VM's host changes its speed by tens of
percent from one minute to the next, so a chain's CPU per tick measured in one run and compared
with another run's mostly compares the host's minutes. Here the chain of checkout A (e.g. a
``git worktree`` of the base commit) and that of checkout B run side by side, each with its own
router, the realtime rate of ``deploy/demo.toml`` (100 Hz) and ``--seconds`` of ticks: both see
the same host speed, the same neighbour and the same load, and the difference between them is
the code's. Each side runs :func:`services.tools.bench.chain.run_chain` of its own checkout, so
any two commits that have it compare (one side starts 0.5 s after the other; the two start-ups overlap neither
window much, as the sim measures from its tick 0). Two chains together take about 70-110 % of the
200 % two cores have: every figure is higher than a chain's alone, and the ratio B/A is the result.
The side started second misses deadlines the first does not (measured both ways round, 2026-12-24:
0 against 4-32 per pair whichever code ran second): compare CPU here, deadlines alone.
``--lockstep``: both chains in lockstep instead, as many ticks as 100 Hz would have in ``--seconds``;
each then gets about one of the two cores, and its ticks/s (``ticks_per_s``) is compared too. In
lockstep the side started second ran ahead whichever code it had (2026-12-24: B/A 1.03 and 1.17 of
the ticks/s, 0.955 and 0.950 of the CPU, for the same two checkouts both ways round). So the pairs
alternate which side starts first (``--same-order``: A always first), and the medians are printed
over all pairs and over the pairs each side started first: trust a difference where both orders
agree.

Prints per pair the CPU ms per tick of each side by role and thread group (``main``: the service
loop, ``python``: other Python threads, ``zenoh``: Zenoh's threads; the mean over a role's K
processes, as ``clarkeflow bench`` reports them), the chain's total and the missed deadlines, then
the ratio B/A of each figure per pair and its median over the pairs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

SIDE = """
import json, sys, tempfile
from pathlib import Path
from services.tools.bench.chain import run_chain
from services.tools.bench.system import config_copy
segments, n, ticks, lockstep = (int(x) for x in sys.argv[1:5])
out = Path(tempfile.mkdtemp(prefix="bench-paired-"))
cfg = config_copy(out, "paired", robot={"segments": segments, "n": n})
r = run_chain(cfg, out / "run", lockstep=bool(lockstep), max_ticks=ticks, run_timeout_s=ticks * 0.05 + 120)
print(json.dumps({"by_role": r.cpu_by_role_ms_per_tick(), "missed": r.missed, "ticks": r.ticks,
                  "ticks_per_s": r.ticks_per_s(r.warmup())}))
"""
"""The side of one checkout (``python -c`` in that checkout: it imports that checkout's code)."""

CHAIN = ("sim", "encoder", "controller", "trajectory")
GROUPS = ("main", "python", "zenoh", "total")


def chain_total(by_role: dict[str, dict[str, float]], segments: int) -> float:
    """CPU ms per tick of the whole chain (sim, K encoders, K controllers, trajectory)."""
    count = {"encoder": segments, "controller": segments}
    return sum(by_role[role]["total"] * count.get(role, 1) for role in CHAIN if role in by_role)


def run_pair(a: Path, b: Path, segments: int, n: int, ticks: int, lockstep: bool = False,
             b_first: bool = False) -> tuple[dict, dict]:
    """Start A's chain, then B's 0.5 s later (B's first with ``b_first``); (A's figures, B's) when
    both have finished."""
    order = (b, a) if b_first else (a, b)
    procs = []
    for checkout in order:
        procs.append(subprocess.Popen([sys.executable, "-c", SIDE, str(segments), str(n), str(ticks), str(int(lockstep))],
                                      cwd=checkout, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        time.sleep(0.5)
    results = []  # in start order (A and B may be the same checkout)
    for checkout, p in zip(order, procs):
        out, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"{checkout}: the chain failed (exit {p.returncode}): {err[-2000:]}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    return (results[1], results[0]) if b_first else (results[0], results[1])


def medians(ratios: list[tuple[float, bool]]) -> dict[str, float]:
    """The median B/A over all pairs (``all``) and over the pairs each side started first
    (``a_first``, ``b_first``; only those that occurred), from (B/A, whether B started first)."""
    out = {"all": statistics.median(r for r, _ in ratios)}
    for name, b_first in (("a_first", False), ("b_first", True)):
        values = [r for r, first in ratios if first == b_first]
        if values:
            out[name] = statistics.median(values)
    return out


def figures(side: dict, segments: int) -> dict[str, float]:
    """``role.group`` -> CPU ms per tick, plus ``chain`` (the total), ``ticks_per_s`` and ``missed``."""
    out = {f"{role}.{g}": side["by_role"][role][g] for role in CHAIN if role in side["by_role"] for g in GROUPS}
    out["chain"] = round(chain_total(side["by_role"], segments), 3)
    out["ticks_per_s"] = round(side["ticks_per_s"], 1)
    out["missed"] = side["missed"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.paired", description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path, help="checkout A (the base)")
    p.add_argument("b", type=Path, help="checkout B (the change)")
    p.add_argument("--pairs", type=int, default=4, help="an even number gives both orders as many pairs")
    p.add_argument("--seconds", type=float, default=20.0, help="realtime ticks per side, at the config's 100 Hz")
    p.add_argument("--segments", type=int, default=4)
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--lockstep", action="store_true", help="both chains in lockstep (see above)")
    p.add_argument("--same-order", action="store_true", help="A starts first in every pair (default: alternate)")
    args = p.parse_args(argv)
    ticks = int(args.seconds * 100)
    ratios: dict[str, list[tuple[float, bool]]] = {}
    for i in range(args.pairs):
        b_first = not args.same_order and i % 2 == 1
        fa, fb = (figures(s, args.segments) for s in run_pair(args.a.resolve(), args.b.resolve(), args.segments,
                                                            args.n, ticks, args.lockstep, b_first))
        print(f"pair {i + 1} ({'B' if b_first else 'A'} first): chain A {fa['chain']:.3f} ms/tick, B {fb['chain']:.3f} "
              f"(B/A {fb['chain'] / fa['chain']:.3f}); ticks/s A {fa['ticks_per_s']}, B {fb['ticks_per_s']}; "
              f"missed A {fa['missed']}, B {fb['missed']}")
        for name in fa:
            if name != "missed" and fa[name] > 0 and name in fb:
                ratios.setdefault(name, []).append((fb[name] / fa[name], b_first))
        print("  " + json.dumps({"A": fa, "B": fb}))
    print("median B/A over the pairs (CPU ms per tick; < 1: B costs less), and over those A and B started first:")
    for name, values in ratios.items():
        if name in ("chain", "ticks_per_s") or name.endswith((".main", ".zenoh", ".total")):
            m = medians(values)
            by_order = "".join(f", {order.replace('_', ' ')} {m[order]:.3f}" for order in ("a_first", "b_first") if order in m)
            print(f"  {name:20s} {m['all']:.3f}{by_order}  ({', '.join(f'{v:.3f}' for v, _ in values)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
