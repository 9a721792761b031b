"""``clarkeflow planner``: samples feasible goals with the paper's sampler (section IV), seeded.

Publishes one goal per segment (``seg/<k>/goal``, latched; a goal set shares its ``seq`` = move
number) for ``--moves N`` moves (0 = forever); then its state is ``done``. A goal set is issued
ahead of time and its ``t`` is the sim time at which the move starts: 0 for the first (issued at
start-up), and for move m+1 ``[planner] settle_s`` after move m ends (issued as soon as the plan
of move m is seen). The trajectory generator starts the move at the first tick at or after that
time, so in lockstep the whole run is a function of the config and the seed, whenever the
planner's messages happen to arrive (as long as they arrive in time). Until a plan of the goal set
issued last is seen, the same messages are published again every :data:`GOAL_RESEND_S` (a lost goal
would stall the run). A restarted planner learns the moves already issued
from the latched goals and plan, and does not issue a finished move again.

``--retarget-every S`` (S > 0 s of sim time) starts goal set m+1 S after goal set m started
instead, whether move m has ended or not, so the trajectory generator replans mid-move from the
moving state (``[trajectory] on_new_goal = "replan"``) again and again.

The planner also serves the newest Plan it saw to late joiners (a second latch next to the
trajectory generator's own), so a restarted trajectory generator finds the plan it was running
and continues it instead of planning again from its start pose.
"""

from __future__ import annotations

import time

import numpy as np

from common.wire import messages as msg
from common.runtime.node import Node
from common.runtime.scheduling import Scheduling
from common.wire.config import Config
from common.sampling import sample_clarke
from common.runtime.cli import load, service_parser
from services.trajectory import MAX_GOAL_SETS_AHEAD, goal_error


GOAL_RESEND_S = 0.5
"""Until a plan of the goal set issued last is seen, that set is published again this often (wall
s): a goal is published once, and a flood on the goal keys can evict it from the trajectory
generator's input before its loop takes it (seen in tests/integration/test_fuzz_scale.py: the run
then waited for the lost goal forever). The same messages again: the generator ignores a goal set
it has planned, and a pending one is only stored once more."""


class PlannerCore:
    """Goal sampling and move sequencing, without Zenoh."""

    def __init__(self, config: Config, seed: int, moves: int, retarget_every: float = 0.0) -> None:
        p = config.planner
        self.K, self.moves, self.seed = config.K, moves, seed
        self.retarget_every = retarget_every  # s of sim time between goal sets (0: after each move)
        self.d_ref = np.array([layout.d_ref for layout in config.layouts()])
        self.phi_max, self.theta_max, self.uniform_area = p.phi_max, p.theta_max, p.uniform_area
        self.settle_s = p.settle_s
        self.issued = 0          # goal sets published so far (= seq of the newest)
        self.plan: msg.Plan | None = None

    def goals(self, move: int) -> np.ndarray:
        """Goal set number ``move`` (1-based): (K, 2) Clarke, m. Same seed, same goals, also after a restart."""
        rng = np.random.default_rng([self.seed, move])
        unit = sample_clarke(self.K, 1.0, self.phi_max, self.theta_max, rng=rng, uniform_area=self.uniform_area)
        return unit * self.d_ref[:, None]

    def check_goal(self, k: int | None, goal: msg.Clarke) -> str | None:
        """Why a goal seen on ``seg/<k>/goal`` is invalid (then it does not count as issued), or None."""
        if k is None or not 0 <= k < self.K:
            return f"no segment {k} in this robot (0..{self.K - 1})"
        why = goal_error(goal.rho, float(self.d_ref[k]), self.phi_max, self.theta_max)
        if why is None and goal.seq > self.issued + MAX_GOAL_SETS_AHEAD:
            why = (f"seq: goal set {goal.seq} is more than {MAX_GOAL_SETS_AHEAD} ahead of the newest issued "
                   f"{self.issued}: implausible, ignored")
        return why

    def saw_goal(self, seq: int) -> None:
        self.issued = max(self.issued, seq)

    def saw_plan(self, p: msg.Plan) -> None:
        """A plan on the bus: its goal set was issued (by us, perhaps before a restart)."""
        if self.plan is None or p.seq >= self.plan.seq:
            self.plan = p
            self.issued = max(self.issued, p.goal_seq)

    def planned(self, goal_seq: int) -> bool:
        """Whether a plan of goal set ``goal_seq`` (or a newer one) has been seen."""
        return self.plan is not None and self.plan.goal_seq >= goal_seq

    def finished(self) -> bool:
        return self.moves > 0 and self.issued >= self.moves

    def next_move(self) -> int | None:
        """The move to issue now, or None (the newest goal set is not planned yet, or all done)."""
        if self.finished():
            return None
        if self.issued == 0:
            return 1
        if self.plan is None or self.plan.goal_seq < self.issued:
            return None  # the newest goal set is not planned yet: its end is unknown
        return self.issued + 1

    def start_time(self, move: int) -> float:
        """Sim time (s) at which goal set ``move`` starts: 0 for the first, else settle_s after the
        last plan ends (or ``retarget_every`` after the last plan started, mid-move)."""
        if move <= 1 or self.plan is None:
            return 0.0
        if self.retarget_every > 0:
            return self.plan.t0 + self.retarget_every
        return self.plan.t_end + self.settle_s

    def done(self, t: float | None) -> bool:
        """Every move issued, planned and ended, and settle_s of sim time ``t`` passed since."""
        return self.finished() and self.plan is not None and self.plan.goal_seq >= self.issued \
            and t is not None and t >= self.plan.t_end + self.settle_s


def run(node: Node, config: Config, seed: int, moves: int, retarget_every: float = 0.0) -> None:
    """Issue goal sets one move after the other (or every ``retarget_every`` s of sim time);
    wakes on every plan (and every ``IDLE_S``)."""
    keys = node.keys
    core = PlannerCore(config, seed, moves, retarget_every)
    goal_pubs = [node.publisher(keys.goal(k), msg.Clarke, realtime=False, latched=True) for k in range(core.K)]
    plan_latch = node.latch(keys.plan, msg.Plan)  # serves the newest plan, also while the trajectory restarts
    clock: list[float] = []

    def on_goal(g: msg.Clarke, key: str) -> None:
        why = core.check_goal(keys.segment_of(key), g)
        if why:
            node.reject(key, why, g.seq)
        else:
            core.saw_goal(g.seq)

    def on_plan(p: msg.Plan, key: str) -> None:
        if core.plan is None or p.seq >= core.plan.seq:
            core.saw_plan(p)
            plan_latch.hold(p)

    def on_sim_status(st: msg.Status, key: str) -> None:  # sim time at the Status rate: no per-tick delivery
        if st.service == "sim":
            clock[:] = [st.t]
            node.sim_time = st.t

    # goals are read when a plan (or the idle timeout, IDLE_S) wakes the loop: room for what arrives meanwhile
    node.subscribe(keys.goal("*"), msg.Clarke, on_goal, depth=max(256, 4 * core.K), latched=True)
    node.subscribe(keys.plan, msg.Plan, on_plan, latched=True, trigger=True)
    node.subscribe(keys.status("sim"), msg.Status, on_sim_status)
    node.set_state(msg.State.CATCHING_UP)
    node.wait_latched()
    node.ready()
    node.set_state(msg.State.WAITING)
    sent: list[bytes] = []  # the payloads of the goal set issued last, until a plan of it is seen
    sent_seq = 0
    resend_at = 0.0
    while node.running:
        node.spin()
        t = clock[0] if clock else None
        node.detail["moves_issued"] = core.issued
        move = core.next_move()
        if move is not None:
            stamp, start = msg.now_ns(), core.start_time(move)
            sent = [pub.put(msg.Clarke(seq=move, t=start, stamp_ns=stamp, rho=msg.vec2(rho)))
                    for pub, rho in zip(goal_pubs, core.goals(move))]
            sent_seq = move
            resend_at = time.monotonic() + GOAL_RESEND_S
            core.saw_goal(move)
            node.set_state(msg.State.RUNNING)
            node.log(f"move {move}{'/' + str(moves) if moves else ''}: goals issued at t = "
                     f"{t if t is not None else 0.0:.2f} s, to start at t = {start:.2f} s")
        elif sent and not core.planned(sent_seq) and time.monotonic() >= resend_at:
            for pub, payload in zip(goal_pubs, sent):  # the same messages: a duplicate changes nothing
                pub.put_raw(payload)
            resend_at = time.monotonic() + GOAL_RESEND_S
        elif core.done(t):
            node.set_state(msg.State.DONE)


def main(argv: list[str], prog: str = "clarkeflow planner") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    p.add_argument("--seed", type=int, help="seed of the goal sampler (default [planner] seed)")
    p.add_argument("--moves", type=int, help="point-to-point moves, 0 = forever (default [planner] moves)")
    p.add_argument("--retarget-every", type=float, default=0.0, metavar="S",
                   help="start a new goal set every S s of sim time, mid-move (default 0: after each move)")
    args, config, settings = load(p, argv)
    seed = config.planner.seed if args.seed is None else args.seed
    moves = config.planner.moves if args.moves is None else args.moves
    if moves < 0:
        p.exit(2, f"{prog}: --moves {moves} must be >= 0\n")
    if not (args.retarget_every >= 0 and args.retarget_every < float("inf")):
        p.exit(2, f"{prog}: --retarget-every {args.retarget_every} must be a finite number >= 0\n")
    with Node("planner", settings, watch_peers=("trajectory",),
              scheduling=Scheduling.from_config(config, "observer")) as node:
        run(node, config, seed, moves, args.retarget_every)
    return 0
