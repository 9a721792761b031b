"""``clarkeflow encoder --segment k``: joint values -> Clarke coordinates (the paper's encoder).

Encodes the robot's measured joints of segment k (``joints/measured``) with the segment's layout
(M_P, a least-squares projection onto the manifold, so measurement noise is filtered the way the
paper describes) and publishes ``measured``. A joint vector farther from the manifold than
``[encoder] residual_tol_m`` is rejected on ``@errors``.

With ``--external`` it is the external-input encoder instead (``services.external_encoder``).
"""

from __future__ import annotations

import numpy as np

from common.wire import messages as msg
from common.runtime.node import Node
from common.clarke import JointLayout, residual
from common.runtime.cli import load, service_parser

RESIDUAL_TOL_M = 1e-3
"""Measured joints farther than this (m, Euclidean) from the manifold are rejected (10x noise)."""


class MeasuredEncoder:
    """Pure step: a validated Joints message -> a Clarke message (or a reason to reject)."""

    def __init__(self, layout: JointLayout, tol_m: float = RESIDUAL_TOL_M) -> None:
        self.layout = layout
        self.tol_m = tol_m
        self.last_seq = -1

    def step(self, joints: msg.Joints) -> msg.Clarke | str | None:
        """Clarke message for ``joints``; a str reason if invalid; None for a duplicate."""
        if len(joints.q) != self.layout.n:
            return f"q: expected {self.layout.n} joint values, got {len(joints.q)}"
        q = np.asarray(joints.q)
        r = float(residual(q, self.layout))
        if r > self.tol_m:
            return f"q: off the manifold by {r:.3e} m, tolerance {self.tol_m:.1e} m"
        if joints.seq < self.last_seq:
            return f"seq: {joints.seq} is older than the last encoded {self.last_seq}"
        self.last_seq = joints.seq
        return msg.Clarke(seq=joints.seq, t=joints.t, stamp_ns=joints.stamp_ns,
                          rho=msg.vec2(self.layout.encode(q)))


def run(node: Node, layout: JointLayout, k: int) -> None:
    keys = node.keys
    pub = node.publisher(keys.measured(k), msg.Clarke)
    node.subscribe(keys.joints_measured(k), "joints")
    encoder = MeasuredEncoder(layout)
    node.set_state("running")
    while node.running:
        for ev in node.events(timeout=0.2):
            joints = node.decode(ev, msg.Joints)
            if joints is None:
                continue
            out = encoder.step(joints)
            if isinstance(out, str):
                node.reject(ev.key, out, joints.seq)
            elif out is not None:
                pub.put(out)
                node.sim_time = out.t
                node.rate.mark()


def main(argv: list[str], prog: str = "clarkeflow encoder") -> int:
    p = service_parser(prog, __doc__.splitlines()[0], segment=True)
    p.add_argument("--external", action="store_true",
                   help="encode external joint streams (joints/external) into setpoints")
    args, config, settings = load(p, argv)
    if args.external:
        from services import external_encoder
        return external_encoder.run_from_args(args, config, settings)
    with Node("encoder", settings, segment=args.segment, watch_peers=("sim", f"controller/{args.segment}")) as node:
        run(node, config.segments[args.segment].layout(), args.segment)
    return 0
