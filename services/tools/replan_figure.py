"""The README's replanning figure: one move replanned mid-move, joint space, across the switch.

``python -m services.tools.replan_figure [--out docs/replanning.png]`` (needs matplotlib, the
``bench`` extra). Table I (4 segments, n = 5, d = 10 mm, v_max = a_max = 0.01), the paper's mode:
a move from the straight start to a sampled goal set (seed 3), replaced at t = ``SWITCH_S`` by a
new goal set (seed 4) through :func:`common.trajectory.replan`. Rows: desired joint values,
velocities and accelerations of two segments (one on the direct heptic, one braking first when
the goals make one brake), decoded with the segment's layout; dashed: the first plan had it run
on; the dotted lines are +-v_max and +-a_max.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common.sampling import sample_clarke
from common.trajectory import motion_state, plan, replan
from common.wire.config import default_config_path, load_config

SWITCH_S = 2.0
"""Sim time of the switch (s)."""
SEEDS = (3, 4)
"""Seeds of the first and the second goal set."""


def figure_data(config_path: Path | None = None) -> dict:
    """Both plans and the sampled joint trajectories of every segment (the figure's numbers)."""
    config = load_config(config_path or default_config_path())
    layouts = config.layouts()
    lim, phi_max, theta_max = config.limits, config.planner.phi_max, config.planner.theta_max
    d_ref = np.array([lay.d_ref for lay in layouts])[:, None]
    starts = np.array([s.start for s in config.segments])
    goals = [sample_clarke(config.K, 1.0, phi_max, theta_max, rng=np.random.default_rng(s)) * d_ref for s in SEEDS]
    T1, first = plan(starts, goals[0], layouts, lim.v_max, lim.a_max, mode=config.trajectory.mode)
    rows = [motion_state(tr, SWITCH_S) for tr in first]
    state = [np.array([r[i] for r in rows]) for i in range(4)]
    second = replan(state[0], goals[1], layouts, lim.v_max, lim.a_max, *state[1:], mode=config.trajectory.mode,
                    t0=SWITCH_S)
    t = np.arange(0.0, second.T + SWITCH_S + 0.5, config.sim.dt / 4)
    out = {"t": t, "T1": T1, "replan": second, "v_max": lim.v_max, "a_max": lim.a_max, "segments": []}
    for k, layout in enumerate(layouts):
        old = first[k].sample(t)
        new = second.motions[k].sample(t)
        ran = [np.where((t < SWITCH_S)[:, None], o, n) for o, n in zip(old, new)]
        out["segments"].append({"ran": [layout.decode(x) for x in ran],
                                "planned_before": [layout.decode(x) for x in old]})
    return out


def draw(data: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = data["replan"]
    braking = [k for k in range(len(r.motions)) if r.T_brake[k] > 0]
    shown = [0, braking[0]] if braking and braking[0] != 0 else [0, len(r.motions) - 1]
    fig, axes = plt.subplots(3, 2, figsize=(10, 6.4), sharex=True, dpi=100)
    t = data["t"]
    labels = ("joint value [mm]", "velocity [mm/s]", "acceleration [mm/s²]")
    for col, k in enumerate(shown):
        seg = data["segments"][k]
        profile = f"brake {r.T_brake[k]:.2f} s, then heptic" if r.T_brake[k] > 0 else "direct heptic"
        for row in range(3):
            ax = axes[row, col]
            ax.set_prop_cycle(None)
            ax.plot(t, 1e3 * seg["ran"][row], lw=1.4)
            ax.set_prop_cycle(None)
            after = t >= SWITCH_S
            ax.plot(t[after], 1e3 * seg["planned_before"][row][after], lw=0.8, ls="--", alpha=0.6)
            ax.axvline(SWITCH_S, color="k", lw=0.8)
            if row:
                bound = 1e3 * (data["v_max"] if row == 1 else data["a_max"])
                for b in (bound, -bound):
                    ax.axhline(b, color="grey", lw=0.8, ls=":")
            if col == 0:
                ax.set_ylabel(labels[row])
            if row == 0:
                ax.set_title(f"segment {k}: {profile}", fontsize=10)
        axes[2, col].set_xlabel("sim time [s]")
    fig.suptitle(f"Replanned at t = {SWITCH_S:g} s (new goals; first plan dashed): continuous in position, "
                 f"velocity, acceleration; all segments end at t = {SWITCH_S + r.T:.2f} s", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/replanning.png", help="PNG to write (default docs/replanning.png)")
    p.add_argument("--config", help="system configuration TOML (default deploy/demo.toml)")
    args = p.parse_args(argv)
    draw(figure_data(Path(args.config) if args.config else None), Path(args.out))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
