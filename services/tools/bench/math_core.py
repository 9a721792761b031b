"""Section ``math``: throughput of the math core (``common``) against in-run baselines.

- ``sample_clarke`` (vectorised, rejection-free) vs a per-sample Python loop of the same formula
  (``random`` + ``math``, the fastest plain-Python version), vs a loop of ``sample_clarke(1)``
  calls (the per-call overhead, what a sample-at-a-time caller pays) and vs a joint-space rejection
  sampler (each joint uniform in [-d phi_max, d phi_max], kept when its distance from the manifold
  is within ``REJECTION_TOL_M`` and phi <= phi_max; vectorised, so the comparison is fair);
- ``JointLayout.encode``/``decode`` samples/s for n = 3..64 and batch sizes 1..10^6;
- ``segment_transform`` and ``backbone`` frames/s; ``plan`` for 4 segments; the controller law;
- ``replan`` of 4 segments from a moving state (mid-move of a plan from rest, to a new goal), per
  plan, both modes, and its duration against the baseline "stop, then plan from rest"
  (``stop`` + ``plan`` from the stop points) on the same cases;
- per-call overhead at batch size 1 (a single vector: what a 100 Hz loop pays), separately.

Timing: ``timeit`` with auto-ranged loop counts, best (minimum) of ``REPEAT`` repeats, which is
the least noisy estimator on a shared machine. Every random source is seeded.
"""

from __future__ import annotations

import math
import random
import time
import timeit
from typing import Callable

import numpy as np

from common.clarke import JointLayout, residual
from common.control import ClarkeController
from common.kinematics import backbone, segment_transform
from common.sampling import sample_clarke
from common.trajectory import PlanMode, motion_state, plan, replan, stop

D = 0.01                      # m, Table I
L = 0.07                      # m
PHI_MAX = 2 * math.pi / 3     # rad
THETA_MAX = math.pi           # rad
REJECTION_TOL_M = 1e-3
"""Distance from the manifold (m) the rejection baseline accepts: the encoder's tolerance for
measured joints (services.encoder.RESIDUAL_TOL_M, 10x the noise). With the strict
common.clarke.ON_MANIFOLD_TOL_M (1e-9 m) its success rate is ~1e-22: it would never finish."""
REPEAT = 5

FULL = {"n": (3, 4, 5, 8, 16, 32, 64), "batches": (1, 10, 100, 1_000, 10_000, 100_000, 1_000_000),
        "sampler": 1_000_000, "loop": 200_000, "rejection_draws": 10_000_000, "frames_batch": 100_000,
        "backbone_batch": 1_000, "min_time": 0.1, "replan_cases": 40}
QUICK = {"n": (3, 5, 64), "batches": (1, 100, 10_000), "sampler": 100_000, "loop": 20_000,
         "rejection_draws": 1_000_000, "frames_batch": 10_000, "backbone_batch": 100, "min_time": 0.003,
         "replan_cases": 3}


def best_time(fn: Callable[[], object], min_time: float = 0.2, repeat: int = REPEAT) -> float:
    """Seconds per call of ``fn``: auto-ranged loop count, minimum over ``repeat`` repeats."""
    timer = timeit.Timer(fn)
    number = 1
    while True:
        t = timer.timeit(number)
        if t >= min_time or number >= 1_000_000:
            break
        number = max(number * 2, int(number * min_time / max(t, 1e-9) * 1.1))
    times = [t / number] + [x / number for x in timer.repeat(repeat=repeat - 1, number=number)]
    return min(times)


def sampler_loop(count: int, d: float, phi_max: float, theta_max: float, rng: random.Random) -> list:
    """The paper's sampler, one sample at a time in plain Python (the loop baseline)."""
    out = []
    scale = phi_max * d
    for _ in range(count):
        modulus = scale * rng.random()
        arg = theta_max * (2.0 * rng.random() - 1.0)
        out.append((modulus * math.cos(arg), modulus * math.sin(arg)))
    return out


def rejection_sample(draws: int, layout: JointLayout, phi_max: float, tol: float,
                     rng: np.random.Generator, chunk: int = 1_000_000) -> tuple[np.ndarray, int]:
    """Joint-space rejection sampling: uniform joints, keep those within ``tol`` of the manifold
    and inside phi <= phi_max. Returns (accepted Clarke coordinates (m, shape (k, 2)), draws)."""
    q_max = layout.d_ref * phi_max  # the largest |rho_i| on the feasible set
    kept = []
    done = 0
    while done < draws:
        m = min(chunk, draws - done)
        q = rng.uniform(-q_max, q_max, size=(m, layout.n))
        ok = residual(q, layout) <= tol
        rb = layout.encode(q[ok])
        ok2 = np.hypot(rb[:, 0], rb[:, 1]) <= layout.d_ref * phi_max
        kept.append(rb[ok2])
        done += m
    return np.concatenate(kept) if kept else np.empty((0, 2)), done


def _rate(items: float, seconds: float) -> float:
    return float(f"{items / seconds:.4g}")


def _us(seconds: float) -> float:
    return round(seconds * 1e6, 3)


def run(quick: bool = False) -> dict:
    """The ``math`` section (see the module docstring)."""
    p = QUICK if quick else FULL
    mt = p["min_time"]
    out: dict = {"method": "timeit, auto-ranged, best of 5 repeats; batch 1 = one vector (rank 0)"}

    # ---- samplers
    n_s = p["sampler"]
    t = best_time(lambda: sample_clarke(n_s, D, PHI_MAX, THETA_MAX, rng=1), mt, 3)
    out["sampler_per_s"] = _rate(n_s, t)
    r = random.Random(2)
    t = best_time(lambda: sampler_loop(p["loop"], D, PHI_MAX, THETA_MAX, r), mt, 3)
    out["sampler_loop_per_s"] = _rate(p["loop"], t)
    out["sampler_speedup_over_loop"] = round(out["sampler_per_s"] / out["sampler_loop_per_s"], 1)
    g = np.random.default_rng(3)
    t1 = best_time(lambda: sample_clarke(1, D, PHI_MAX, THETA_MAX, rng=g), mt)
    out["sampler_us_batch1"] = _us(t1)
    out["sampler_call_loop_per_s"] = _rate(1, t1)  # one sample_clarke(1) call per sample
    out["sampler_speedup_over_call_loop"] = round(out["sampler_per_s"] / out["sampler_call_loop_per_s"], 1)

    layout5 = JointLayout.symmetric(5, D)
    rng = np.random.default_rng(4)
    t0 = time.perf_counter()
    kept, draws = rejection_sample(p["rejection_draws"], layout5, PHI_MAX, REJECTION_TOL_M, rng)
    t_rej = time.perf_counter() - t0
    out["rejection_per_s"] = _rate(len(kept), t_rej)
    out["rejection_draws_per_s"] = _rate(draws, t_rej)
    out["rejection_success_rate"] = float(f"{len(kept) / draws:.4g}")
    out["rejection_accepted"] = int(len(kept))
    out["rejection_n"] = 5
    out["rejection_tol_m"] = REJECTION_TOL_M
    layout3 = JointLayout.symmetric(3, D)
    kept3, draws3 = rejection_sample(p["rejection_draws"] // 10, layout3, PHI_MAX, REJECTION_TOL_M,
                                     np.random.default_rng(5))
    out["rejection_success_rate_n3"] = float(f"{len(kept3) / draws3:.4g}")
    out["sampler_speedup_over_rejection"] = (round(out["sampler_per_s"] / out["rejection_per_s"], 1)
                                             if out["rejection_per_s"] else None)

    # ---- encoder / decoder
    gen = np.random.default_rng(6)
    encode_per_s: dict[str, dict[str, float]] = {}
    decode_per_s: dict[str, dict[str, float]] = {}
    for n in p["n"]:
        lay = JointLayout.symmetric(n, D)
        encode_per_s[str(n)], decode_per_s[str(n)] = {}, {}
        for b in p["batches"]:
            rb = sample_clarke(b, D, PHI_MAX, THETA_MAX, rng=gen)
            if b == 1:
                rb = rb[0]
            q = lay.decode(rb)
            te = best_time(lambda: lay.encode(q), mt, 3)
            td = best_time(lambda: lay.decode(rb), mt, 3)
            encode_per_s[str(n)][str(b)] = _rate(b, te)
            decode_per_s[str(n)][str(b)] = _rate(b, td)
            if n == 5 and b == 1:
                out["encode_us_batch1"] = _us(te)
                out["decode_us_batch1"] = _us(td)
    if "encode_us_batch1" not in out:  # n = 5 not in the list
        lay = layout5
        q1 = lay.decode([0.003, 0.001])
        out["encode_us_batch1"] = _us(best_time(lambda: lay.encode(q1), mt))
        out["decode_us_batch1"] = _us(best_time(lambda: lay.decode([0.003, 0.001]), mt))
    out["encode_per_s"] = encode_per_s
    out["decode_per_s"] = decode_per_s

    # ---- controller and plan (batch 1, what every tick pays)
    ctrl = ClarkeController(kp=10.0, tau_ff=0.2)
    rd, vd, rm = np.array([0.004, 0.001]), np.array([0.001, 0.0]), np.array([0.0039, 0.0011])
    out["controller_us"] = _us(best_time(lambda: ctrl.update(rd, vd, rm), mt))
    out["controller_us_lists"] = _us(best_time(lambda: ctrl.update([0.004, 0.001], [0.001, 0.0], [0.0039, 0.0011]), mt))
    out.update(_service_steps(mt))
    layouts = [layout5] * 4
    starts = np.zeros((4, 2))
    goals = sample_clarke(4, D, PHI_MAX, THETA_MAX, rng=7)
    t = best_time(lambda: plan(starts, goals, layouts, 0.01, 0.01), mt)
    out["plan4_us"] = _us(t)
    out["plan4_per_s"] = _rate(1, t)
    t = best_time(lambda: plan(starts, goals, layouts, 0.01, 0.01, mode=PlanMode.EXACT), mt)
    out["plan4_exact_us"] = _us(t)
    out.update(_replanning(p["replan_cases"], mt, [layout5] * 4))

    # ---- kinematics
    fb = p["frames_batch"]
    rb = sample_clarke(fb, D, PHI_MAX, THETA_MAX, rng=8)
    t = best_time(lambda: segment_transform(rb, D, L), mt, 3)
    out["frames_per_s"] = _rate(fb, t)
    out["segment_transform_us_batch1"] = _us(best_time(lambda: segment_transform(rb[0], D, L), mt))
    bb = p["backbone_batch"]
    rbs = sample_clarke(bb * 4, D, PHI_MAX, THETA_MAX, rng=9).reshape(bb, 4, 2)
    t = best_time(lambda: backbone(rbs, D, L, points=20), mt, 3)
    out["backbone_frames_per_s"] = _rate(bb * 4 * 20, t)
    out["backbone_us_batch1"] = _us(best_time(lambda: backbone(rbs[0], D, L, points=20), mt))
    return out


def replan_cases(count: int, layouts: list[JointLayout], seed: int = 13) -> list[tuple]:
    """Moving states of K segments and new goals: a plan from rest (Table I limits) cut at a uniform
    random fraction of its duration. Returns [(positions, velocities, accelerations, jerks, goals,
    t)], (K, 2) arrays, seeded."""
    rng = np.random.default_rng(seed)
    K = len(layouts)
    cases = []
    for _ in range(count):
        T, trajs = plan(sample_clarke(K, D, PHI_MAX, THETA_MAX, rng=rng), sample_clarke(K, D, PHI_MAX, THETA_MAX, rng=rng),
                        layouts, 0.01, 0.01)
        t = float(rng.uniform(0.05, 0.95)) * T
        rows = [motion_state(tr, t) for tr in trajs]
        state = [np.array([r[i] for r in rows]) for i in range(4)]
        cases.append((*state, sample_clarke(K, D, PHI_MAX, THETA_MAX, rng=rng), t))
    return cases


def _replanning(count: int, min_time: float, layouts: list[JointLayout]) -> dict:
    """µs per ``replan`` (median and max over the cases, both modes) and the retargeted move's
    duration against "stop, then plan from rest" (``stop`` T + ``plan`` T from the stop points)."""
    out: dict = {}
    cases = replan_cases(count, layouts)
    for mode in ("paper", "exact"):
        times, ratios, brakes, baseline_us = [], [], 0, []
        for pos, vel, acc, jerk, goals, t in cases:
            times.append(best_time(lambda: replan(pos, goals, layouts, 0.01, 0.01, vel, acc, jerk, mode=mode, t0=t),
                                   min_time, 3))
            r = replan(pos, goals, layouts, 0.01, 0.01, vel, acc, jerk, mode=mode, t0=t)
            brakes += int(np.count_nonzero(r.T_brake))

            def stop_then_plan():
                s = stop(pos, layouts, 0.01, 0.01, vel, acc, jerk, mode=mode, t0=t)
                return s.T + plan(np.array([m.goal for m in s.motions]), goals, layouts, 0.01, 0.01, mode=mode)[0]

            baseline_us.append(best_time(stop_then_plan, min_time, 3))
            ratios.append(r.T / stop_then_plan())
        suffix = "" if mode == "paper" else "_exact"
        out[f"replan4{suffix}_us"] = _us(float(np.median(times)))
        out[f"replan4{suffix}_us_max"] = _us(max(times))
        out[f"stop_then_plan4{suffix}_us"] = _us(float(np.median(baseline_us)))
        out[f"replan4{suffix}_T_over_stop_then_plan"] = {
            "median": round(float(np.median(ratios)), 4), "max": round(max(ratios), 4),
            "min": round(min(ratios), 4)}
        out[f"replan4{suffix}_brake_share"] = round(brakes / (len(cases) * len(layouts)), 4)
    out["replan_cases"] = len(cases)
    return out


def _service_steps(min_time: float) -> dict:
    """Per-tick compute of the encoder and controller services without Zenoh (their pure steps)."""
    out: dict = {}
    try:
        from common.wire import messages as msg
        from common.wire.config import load_config
        from services.controller import ControllerCore
        from services.encoder import MeasuredEncoder
        from services.tools.bench.system import DEMO_CONFIG
        config = load_config(DEMO_CONFIG)
        lay = config.segments[0].layout()
        enc = MeasuredEncoder(lay)
        q = tuple((lay.decode([0.003, 0.001]) + 1e-5).tolist())
        joints = [msg.Joints(seq=i, t=i * 0.01, stamp_ns=0, q=q) for i in range(2)]

        def enc_step() -> None:
            enc.last_seq = -1
            enc.step(joints[1])
        out["encoder_step_us"] = _us(best_time(enc_step, min_time))
        core = ControllerCore(config, 0)
        sp = msg.Setpoint(seq=1, t=0.01, stamp_ns=0, rho=(0.003, 0.001), rho_dot=(0.001, 0.0), rho_ddot=(0.0, 0.0))
        core.add_setpoint(sp)
        rho_m = np.array([0.0029, 0.0011])
        out["controller_command_us"] = _us(best_time(lambda: core.command(1, 0.01, rho_m, 0.0), min_time))
    except Exception as e:  # noqa: BLE001 - services change under us; the math figures still count
        out["service_steps_error"] = f"{type(e).__name__}: {e}"
    return out
