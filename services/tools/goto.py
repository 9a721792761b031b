"""``clarkeflow goto``: send the robot to a bending angle and plane now, or stop it (replanning).

Publishes one goal set (one ``Clarke v1`` goal per segment on ``clarke/<robot>/seg/<k>/goal``,
sharing a new ``seq``, ``t = 0`` so it starts at the next tick) and waits for the trajectory
generator's ``Plan`` that answers it. The named segments (``--segment K``, repeatable, or
``--all``) go to bending angle ``--phi`` in plane ``--theta`` (one value for all of them, or one
per named segment), in Clarke coordinates of the segment's own layout
(``rho = d_ref phi [cos theta, sin theta]``, eq. ``eq:relation_to_arc``); the other segments keep
the goal they have (the newest latched goal set, else the latched plan, else their start).
While a move runs, the trajectory generator replans from the moving state at once (``[trajectory]
on_new_goal = "replan"``). ``--stop`` instead sends a stop goal set (``stop = true``): every
segment comes to rest as fast as the limits allow.

The new ``seq`` is one more than the newest goal set or plan on the bus, so the planner, which
watches the goal keys, carries on after it. Exit status 0 once the plan is seen, 1 if none comes
within ``--wait-s``. Only zenoh, msgpack (through :mod:`common.wire.messages`) and the project's
wire and math modules: a script of the same kind as ``clarkeflow inject``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

import numpy as np
import zenoh

from common.kinematics import clarke_from_bending
from common.wire import messages as msg
from common.wire.config import Config, ConfigError, default_config_path, load_config
from common.wire.keys import ENCODING
from services.tools.inject import session_config

QUERY_TIMEOUT_S = 1.0
"""How long to wait for the latched goals and plan (s)."""


def goal_rhos(config: Config, current: np.ndarray, segments: list[int], phi: list[float],
              theta: list[float]) -> np.ndarray:
    """The goal set to send: ``current`` with the named segments moved to (phi, theta).

    Parameters
    ----------
    config : the system configuration (layouts: ``d_ref`` of each segment).
    current : numpy.ndarray, shape (K, 2)
        The goals the segments have now (Clarke, m).
    segments : list of int
        Segments to move.
    phi, theta : list of float
        Bending angle and plane (rad): one value for every named segment, or one per segment.

    Returns
    -------
    numpy.ndarray, shape (K, 2)
        Clarke goals in m.
    """
    if len(phi) not in (1, len(segments)) or len(theta) not in (1, len(segments)):
        raise ValueError(f"--phi has {len(phi)} and --theta {len(theta)} values; expected 1 or "
                         f"{len(segments)} (one per named segment)")
    out = np.array(current, dtype=float)
    layouts = config.layouts()
    for i, k in enumerate(segments):
        if not 0 <= k < config.K:
            raise ValueError(f"--segment {k} is not in 0..{config.K - 1}")
        p, th = phi[i if len(phi) > 1 else 0], theta[i if len(theta) > 1 else 0]
        out[k] = clarke_from_bending(p, th, layouts[k].d_ref)
    return out


def current_goals(config: Config, goals: dict[int, dict[int, tuple[float, float]]],
                  plan: msg.Plan | None) -> tuple[np.ndarray, int]:
    """The goals in force and the newest seq on the bus.

    ``goals``: goal seq -> {segment: rho} as read from the latched goal keys; the newest complete
    set wins, else the plan's goals, else the configured starts. Returns ((K, 2) m, newest seq).
    """
    newest = max([*goals, plan.goal_seq if plan else 0, plan.seq if plan else 0, 0])
    complete = [s for s, v in goals.items() if len(v) == config.K]
    if complete and (plan is None or max(complete) >= plan.goal_seq):
        g = goals[max(complete)]
        return np.array([g[k] for k in range(config.K)]), newest
    if plan is not None and len(plan.segments) == config.K:
        return np.array([s.goal for s in plan.segments]), newest
    return np.array([s.start for s in config.segments]), newest


def parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                                epilog="Example: clarkeflow goto --phi 1.0 --theta 0.5 --segment 0 --segment 2")
    p.add_argument("--phi", type=float, nargs="+", help="bending angle(s), rad")
    p.add_argument("--theta", type=float, nargs="+", default=[0.0], help="bending plane(s), rad (default 0)")
    p.add_argument("--segment", type=int, action="append", metavar="K", help="segment to move (repeatable)")
    p.add_argument("--all", action="store_true", help="move every segment")
    p.add_argument("--stop", action="store_true", help="bring every segment to rest as fast as the limits allow")
    p.add_argument("--wait-s", type=float, default=5.0, help="wait this long for the plan, s (default 5)")
    p.add_argument("--config", default=str(default_config_path()),
                   help="system configuration TOML (layouts, robot name, endpoints; default deploy/demo.toml)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh router endpoint (repeatable; default the config's [zenoh] connect)")
    p.add_argument("--robot", help="robot name (default the config's [robot] name)")
    return p


def _read_latched(session: zenoh.Session, root: str, K: int):
    goals: dict[int, dict[int, tuple[float, float]]] = {}
    plan = None
    for reply in session.get(f"{root}/seg/*/goal", timeout=QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            g = msg.decode(msg.Clarke, reply.ok.payload.to_bytes())
            k = int(str(reply.ok.key_expr).split("/")[-2])
        except (msg.MessageError, ValueError):
            continue
        if 0 <= k < K and not g.stop:
            goals.setdefault(g.seq, {})[k] = g.rho
    for reply in session.get(f"{root}/plan", timeout=QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            p = msg.decode(msg.Plan, reply.ok.payload.to_bytes())
        except msg.MessageError:
            continue
        if plan is None or p.seq > plan.seq:
            plan = p
    return goals, plan


def main(argv: list[str], prog: str = "clarkeflow goto") -> int:
    ap = parser(prog)
    args = ap.parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as e:
        ap.exit(2, f"{prog}: {e}\n")
    if args.stop == (args.phi is not None):
        ap.exit(2, f"{prog}: give either --phi (with --segment K or --all) or --stop\n")
    segments = list(range(config.K)) if args.all else (args.segment or [])
    if args.phi is not None and not segments:
        ap.exit(2, f"{prog}: name the segments to move (--segment K, repeatable) or --all\n")
    if not (math.isfinite(args.wait_s) and args.wait_s > 0):
        ap.exit(2, f"{prog}: --wait-s = {args.wait_s!r}; bound: a finite number > 0\n")
    robot = args.robot or config.robot.name
    root = f"clarke/{robot}"
    with zenoh.open(session_config(args.connect or list(config.bus().connect))) as session:
        latched_goals, latched_plan = _read_latched(session, root, config.K)
        current, newest = current_goals(config, latched_goals, latched_plan)
        try:
            rhos = current if args.stop else goal_rhos(config, current, segments, args.phi, args.theta)
        except ValueError as e:
            ap.exit(2, f"{prog}: {e}\n")
        seq = newest + 1
        answer: list[msg.Plan] = []
        seen = threading.Event()

        def on_plan(sample: zenoh.Sample) -> None:
            try:
                p = msg.decode(msg.Plan, sample.payload.to_bytes())
            except msg.MessageError:
                return
            if p.goal_seq == seq:
                answer.append(p)
                seen.set()

        sub = session.declare_subscriber(f"{root}/plan", on_plan)
        encoding = zenoh.Encoding(ENCODING).with_schema(f"clarkeflow/Clarke/v{msg.SCHEMA_VERSION}")
        pubs = [session.declare_publisher(f"{root}/seg/{k}/goal", encoding=encoding) for k in range(config.K)]
        deadline = time.monotonic() + args.wait_s
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.02)
        stamp = msg.now_ns()
        for pub, rho in zip(pubs, rhos):
            pub.put(msg.encode(msg.Clarke(seq=seq, t=0.0, stamp_ns=stamp, rho=msg.vec2(rho), stop=args.stop)))
        what = "stop" if args.stop else "goals " + ", ".join(f"seg {k}: [{r[0]:.5f}, {r[1]:.5f}]"
                                                             for k, r in enumerate(rhos))
        print(f"[goto] goal set {seq}: {what}", file=sys.stderr, flush=True)
        ok = seen.wait(max(0.0, deadline - time.monotonic()))
        sub.undeclare()
        for pub in pubs:
            pub.undeclare()
    if not ok:
        print(f"[goto] no plan for goal set {seq} within {args.wait_s:g} s", file=sys.stderr)
        return 1
    p = answer[0]
    how = f"replacing plan {p.replaces}" if p.replaces else "from rest"
    print(f"[goto] plan {p.seq} ({how}): T = {p.T:.3f} s from t = {p.t0:.2f} s, ends at t = {p.t_end:.2f} s",
          file=sys.stderr)
    return 0
