"""The demo's summary: figures and checks computed from the recorded messages of one run.

Definitions (all in SI units; joint values from decoding Clarke setpoints with the segment layout):

- ``max_joint_vel_desired`` / ``max_joint_acc_desired``: max over ticks and joints of
  |M_P^-1 rho_dot_d| and |M_P^-1 rho_ddot_d| of the trajectory setpoints.
- ``final_error_clarke``: |mean over the last ``FINAL_WINDOW`` ticks of (rho_d - rho_m)| (m); averaging
  over 0.1 s removes the zero-mean measurement noise, so this is the tracking error, not the noise.
- ``final_error_joint``: the same in joint space, inf-norm over joints (m).
- ``rmse_tracking_clarke``: RMS over all ticks of |rho_d - rho_m| (m), noise included.
- ``max_constraint_residual``: max over every joint command of the run (up to the last move's end plus
  ``settle_s``, like every other figure) of its distance from the manifold (m).
- ``t_end``: sim time of the first tick at rest after the last plan's motion (the tick after the
  last setpoint with nonzero velocity); ``synchronised_end`` checks that every moving segment's
  ``t_end`` is the same and lies within one tick after the plan's ``t0 + T``.

Every figure and check is computed from what the services published (``services_only``: samples
with a clarkeflow publisher's source info, and on one-publisher keys only the owner's), so traffic
injected on a key can neither fail nor pass a check; ``foreign_messages`` counts it separately.

The tracking figures use the ticks up to the end of the run as the planner defines it (the last
plan's end + ``[planner] settle_s``), not the few ticks the sim runs on while everything stops, so
two lockstep runs with one seed give identical figures.
"""

from __future__ import annotations

import numpy as np

from common.clarke import residual
from common.wire.config import Config
from common.wire.messages import ClockMode

FINAL_WINDOW = 10
CONSTRAINT_TOL_M = 1e-9


def _by_seq(messages) -> dict[int, object]:
    return {m.seq: m for m in messages}


def run_end(rec, config: Config) -> float:
    """Sim time (s) at which the run is over: the last plan's end + settle_s (inf without a plan)."""
    plans = rec.get("plan", services_only=True)
    return plans[-1].t_end + config.planner.settle_s if plans else float("inf")


def segment_figures(rec, config: Config, k: int) -> dict:
    layout = config.segments[k].layout()
    end = run_end(rec, config) + 1e-9
    setpoints = _by_seq(m for m in rec.get("setpoint", k, services_only=True) if m.t <= end)
    measured = _by_seq(rec.get("measured", k, services_only=True))
    jmeasured = _by_seq(rec.get("joints/measured", k, services_only=True))
    commands = list(_by_seq(m for m in rec.get("joints/command", k, services_only=True) if m.t <= end).values())
    plans = rec.get("plan", services_only=True)
    ticks = sorted(set(setpoints) & set(measured))
    out = {"segment": k, "n": layout.n, "ticks": len(ticks)}
    if not ticks:
        return {**out, "T": None, "t_end": None, "max_joint_vel_desired": None, "max_joint_acc_desired": None,
                "final_error_clarke": None, "final_error_joint": None, "rmse_tracking_clarke": None,
                "max_constraint_residual": None}
    vel = np.array([setpoints[i].rho_dot for i in ticks])
    acc = np.array([setpoints[i].rho_ddot for i in ticks])
    rho_d = np.array([setpoints[i].rho for i in ticks])
    rho_m = np.array([measured[i].rho for i in ticks])
    err = rho_d - rho_m
    tail = ticks[-FINAL_WINDOW:]
    final_err = np.mean(np.array([setpoints[i].rho for i in tail]) - np.array([measured[i].rho for i in tail]), axis=0)
    joint_tail = [i for i in tail if i in jmeasured]
    if joint_tail:
        q_err = np.mean(layout.decode(np.array([setpoints[i].rho for i in joint_tail]))
                        - np.array([jmeasured[i].q for i in joint_tail]), axis=0)
        final_joint = float(np.max(np.abs(q_err)))
    else:
        final_joint = None
    res = residual(np.array([c.q for c in commands]), layout) if commands else np.zeros(1)
    t_end = None
    if plans:
        moving = [i for i in ticks if setpoints[i].t >= plans[-1].t0 - 1e-9 and any(setpoints[i].rho_dot)]
        t_end = round(setpoints[moving[-1]].t + config.sim.dt, 9) if moving else None
    return {**out,
            "T": plans[-1].T if plans else 0.0,
            "t_end": t_end,
            "T_own": plans[-1].segments[k].T_own if plans and k < len(plans[-1].segments) else None,
            "max_joint_vel_desired": float(np.max(np.abs(layout.decode(vel)))),
            "max_joint_acc_desired": float(np.max(np.abs(layout.decode(acc)))),
            "final_error_clarke": float(np.hypot(*final_err)),
            "final_error_joint": final_joint,
            "rmse_tracking_clarke": float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))),
            "max_constraint_residual": float(np.max(res))}


def latest_details(rec, names: list[tuple[str, int | None]]) -> dict[str, dict]:
    """The Status ``detail`` last heard from each (service, segment) of ``names``, by ``service[/k]``."""
    out = {}
    for service, k in names:
        status = rec.latest_status(service, k)
        if status is not None:
            out[service if k is None else f"{service}/{k}"] = status.detail or {}
    return out


def chain_scheduling(rec, config: Config) -> dict[str, str]:
    """The CPU policy each service of the control chain reports (Status ``detail.scheduling``;
    ``other`` where it applied none, as in lockstep): the sim, the trajectory generator, every encoder
    and controller. One policy for all is the healthy case: a chain service left at the default
    policy while the rest runs real-time waits behind them for a core."""
    names = [("sim", None), ("trajectory", None)] + [(s, k) for k in range(config.K) for s in ("encoder", "controller")]
    return {name: (d.get("scheduling") or {}).get("policy", "other") for name, d in latest_details(rec, names).items()}


def late_setpoints(rec, config: Config) -> dict[str, dict]:
    """Per controller, from its Status: ``late_setpoint_ticks``, how many ticks it commanded before
    that tick's trajectory setpoint had arrived (the newest extrapolated; realtime only, a lockstep
    controller waits for it), and ``late_setpoint_at``, the first of them (summary fields of the
    same names)."""
    details = latest_details(rec, [("controller", k) for k in range(config.K)])
    return {field: {name: d[field] for name, d in details.items() if d.get(field) is not None}
            for field in ("late_setpoint_ticks", "late_setpoint_at")}


def synchronised(per: list[dict], plans, dt: float) -> bool:
    """Every segment's trajectory lasts the plan's T and the moving ones stop at the same tick."""
    if not plans or len({p["T"] for p in per}) != 1:
        return False
    ends = {p["t_end"] for p in per if p["t_end"] is not None}
    if not ends:
        return plans[-1].T == 0.0
    if len(ends) != 1:
        return False
    t_end = ends.pop()
    return plans[-1].t_end - 1e-9 <= t_end <= plans[-1].t_end + dt + 1e-9


def summarize(rec, config: Config, *, mode: ClockMode, seed: int, moves: int, wall_time_s: float,
              processes: list[dict], missed: int) -> dict:
    """The ``summary.json`` document (see README, "The demo")."""
    per = [segment_figures(rec, config, k) for k in range(config.K)]
    scheduling = chain_scheduling(rec, config)
    clock = rec.get("clock", services_only=True)
    ticks = len({m.seq for m in clock})
    missing = (max((m.seq for m in clock), default=-1) + 1) - ticks
    sim_time = max((m.t for m in clock), default=0.0)
    plans = rec.get("plan", services_only=True)
    lim = config.limits
    tol = 1e-9
    noise = config.sim.noise
    checks = {
        "moves_completed": len({p.goal_seq for p in plans}) >= moves if moves else bool(plans),
        "desired_joint_velocity_within_v_max": all(p["max_joint_vel_desired"] is not None and
                                                   p["max_joint_vel_desired"] <= lim.v_max * (1 + tol) for p in per),
        "desired_joint_acceleration_within_a_max": all(p["max_joint_acc_desired"] is not None and
                                                       p["max_joint_acc_desired"] <= lim.a_max * (1 + tol) for p in per),
        "synchronised_end": synchronised(per, plans, config.sim.dt),
        "final_error_below_noise": all(p["final_error_clarke"] is not None and
                                       p["final_error_clarke"] < max(noise, 1e-6) for p in per),
        "commands_on_manifold": all(p["max_constraint_residual"] is not None and
                                    p["max_constraint_residual"] <= CONSTRAINT_TOL_M for p in per),
        "deadlines": missed == 0,
        "processes_exited_0": all(r["exit"] == 0 for r in processes),
        "published_messages_valid": not rec.invalid,
        "chain_scheduling_uniform": len(set(scheduling.values())) <= 1,
        "recording_complete": missing == 0,
    }
    return {
        "ok": all(checks.values()),
        "checks": checks,
        "mode": mode,
        "segments": config.K,
        "n": [s.n for s in config.segments] if len({s.n for s in config.segments}) > 1 else config.segments[0].n,
        "moves": moves,
        "seed": seed,
        "sim_time_s": round(sim_time, 6),
        "wall_time_s": round(wall_time_s, 3),
        "ticks": ticks,
        "missed_deadlines": missed,
        "v_max": lim.v_max,
        "a_max": lim.a_max,
        "max_constraint_residual": max((p["max_constraint_residual"] or 0.0) for p in per),
        "invalid_messages": len(rec.invalid),
        "foreign_messages": {"second_publisher": dict(rec.foreign), "invalid_without_source": len(rec.invalid_foreign)},
        "recorded_ticks_missing": missing,
        "processes": processes,
        "chain_scheduling": scheduling,
        **late_setpoints(rec, config),
        "per_segment": per,
    }
