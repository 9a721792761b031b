"""``clarkeflow encoder --segment k``: joint values -> Clarke coordinates (the paper's encoder).

Encodes the robot's measured joints of segment k (``joints/measured``) with the segment's layout
(M_P, a least-squares projection onto the manifold, so measurement noise is filtered the way the
paper describes) and publishes ``measured``. A joint vector farther from the manifold than
:data:`RESIDUAL_TOL_M` is rejected on ``@errors``.

With ``--external`` it is the external-input encoder instead (``services.external_encoder``).
"""

from __future__ import annotations

from common.wire import messages as msg
from common.runtime.node import Node
from common.runtime.scheduling import Scheduling
from common.clarke import JointLayout
from common.wire.outcome import Outcome
from common.runtime.cli import load, service_parser

RESIDUAL_TOL_M = 1e-3
"""Measured joints farther than this (m, Euclidean) from the manifold are rejected (10x noise)."""


class MeasuredEncoder:
    """Pure core: a Joints message of the robot's measured joints -> the Clarke message to publish."""

    def __init__(self, layout: JointLayout, tol_m: float = RESIDUAL_TOL_M) -> None:
        self.layout = layout
        self.tol_m = tol_m
        self.last_seq = -1

    def step(self, joints: msg.Joints) -> Outcome:
        """Publish ``measured`` for ``joints``, or reject it (wrong length, off the manifold, older
        than the last encoded tick)."""
        out = Outcome()
        if len(joints.q) != self.layout.n:
            return out.reject(f"q: expected {self.layout.n} joint values, got {len(joints.q)}", joints.seq)
        rho, r = self.layout.encode_one(joints.q)
        if not r <= self.tol_m:  # a NaN residual (no decoded message has one) is off the manifold too
            return out.reject(f"q: off the manifold by {r:.3e} m, tolerance {self.tol_m:.1e} m", joints.seq)
        if joints.seq < self.last_seq:
            return out.reject(f"seq: {joints.seq} is older than the last encoded {self.last_seq}", joints.seq)
        self.last_seq = joints.seq
        return out.put("measured", msg.Clarke(seq=joints.seq, t=joints.t, stamp_ns=joints.stamp_ns, rho=rho))


def run(node: Node, layout: JointLayout, k: int) -> None:
    """Encode every ``joints/measured`` of segment k into ``measured`` (the loop wakes per tick)."""
    keys = node.keys
    outputs = {"measured": node.publisher(keys.measured(k), msg.Clarke)}
    encoder = MeasuredEncoder(layout)

    def on_joints(joints: msg.Joints, key: str) -> None:
        node.apply(encoder.step(joints), key, outputs)
        node.sim_time = joints.t
        node.rate.mark()

    # the clock only for its mode (real-time scheduling in realtime runs), read when a tick wakes the
    # loop; then dropped: K deliveries per tick less on the chain's two cores
    def on_clock(tick: msg.Tick, key: str) -> None:
        node.clock_mode(tick.lockstep)
        node.unsubscribe(clock)

    clock = node.subscribe(keys.clock, msg.Tick, on_clock)
    node.subscribe(keys.joints_measured(k), msg.Joints, on_joints, trigger=True)
    node.ready()
    node.set_state(msg.State.RUNNING)
    while node.running:
        node.spin()


def main(argv: list[str], prog: str = "clarkeflow encoder") -> int:
    p = service_parser(prog, __doc__.splitlines()[0], segment=True)
    p.add_argument("--external", action="store_true",
                   help="encode external joint streams (joints/external) into setpoints")
    args, config, settings = load(p, argv)
    if args.external:
        from services import external_encoder
        return external_encoder.run_from_args(args, config, settings)
    with Node("encoder", settings, segment=args.segment, watch_peers=("sim", f"controller/{args.segment}"),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        run(node, config.segments[args.segment].layout(), args.segment)
    return 0
