"""``clarkeflow planner``: samples feasible goals with the paper's sampler (section IV), seeded.

Publishes one goal per segment (``seg/<k>/goal``, latched; a goal set shares its ``seq`` = move
number) as soon as the trajectory generator is up and the clock runs, and the next set once the
previous move has ended and ``[planner] settle_s`` of sim time has passed, for ``--moves N`` moves
(0 = forever). Then its state is ``done``. A restarted planner learns the moves already issued
from the latched goals and plan, and does not issue a finished move again.
"""

from __future__ import annotations

import numpy as np

from common import messages as msg
from common.bus import Node, alive_services, clarke
from common.config import Config
from common.sampling import sample_clarke
from services.base import load, service_parser


class PlannerCore:
    """Goal sampling and move sequencing, without Zenoh."""

    def __init__(self, config: Config, seed: int, moves: int) -> None:
        p = config.planner
        self.K, self.moves, self.seed = config.K, moves, seed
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

    def saw_goal(self, seq: int) -> None:
        self.issued = max(self.issued, seq)

    def saw_plan(self, p: msg.Plan) -> None:
        if self.plan is None or p.seq >= self.plan.seq:
            self.plan = p

    def finished(self) -> bool:
        return self.moves > 0 and self.issued >= self.moves

    def next_move(self, t: float) -> int | None:
        """The move to issue at sim time ``t``, or None (previous still running, or all done)."""
        if self.issued == 0:
            return 1
        if self.plan is None or self.plan.goal_seq < self.issued:
            return None  # the newest goal set is not planned yet
        if t < self.plan.t_end + self.settle_s:
            return None
        return None if self.finished() else self.issued + 1


def run(node: Node, config: Config, seed: int, moves: int) -> None:
    keys = node.keys
    core = PlannerCore(config, seed, moves)
    goal_pubs = [node.publisher(keys.goal(k), msg.Clarke, realtime=False, latched=True) for k in range(core.K)]
    node.subscribe(keys.goal("*"), "goal", depth=4 * core.K, latched=True)
    node.subscribe(keys.plan, "plan", depth=4, latched=True)
    node.subscribe(keys.clock, "clock", depth=4)
    node.set_state("catching-up")
    node.wait_latched()
    node.set_state("waiting")
    t = None
    trajectory_up = False
    while node.running:
        for ev in node.events(timeout=0.2):
            if ev.tag == "goal":
                g = node.decode(ev, msg.Clarke)
                if g is not None:
                    core.saw_goal(g.seq)
            elif ev.tag == "plan":
                p = node.decode(ev, msg.Plan)
                if p is not None:
                    core.saw_plan(p)
            elif ev.tag == "clock":
                tick = node.decode(ev, msg.Tick)
                if tick is not None:
                    t = node.sim_time = tick.t
        node.detail["moves_issued"] = core.issued
        if t is None:
            continue
        if not (trajectory_up or core.issued):
            trajectory_up = "trajectory" in alive_services(node.session, keys, 0.2)
            continue
        move = core.next_move(t)
        if move is not None:
            stamp = msg.now_ns()
            for k, (pub, rho) in enumerate(zip(goal_pubs, core.goals(move))):
                pub.put(msg.Clarke(seq=move, t=t, stamp_ns=stamp, rho=clarke(rho)))
            core.saw_goal(move)
            node.set_state("running")
            node.log(f"move {move}{'/' + str(moves) if moves else ''}: goals issued at t = {t:.2f} s")
        elif core.finished() and core.plan is not None and core.plan.goal_seq >= core.issued \
                and t >= core.plan.t_end + core.settle_s:
            node.set_state("done")


def main(argv: list[str], prog: str = "clarkeflow planner") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    p.add_argument("--seed", type=int, help="seed of the goal sampler (default [planner] seed)")
    p.add_argument("--moves", type=int, help="point-to-point moves, 0 = forever (default [planner] moves)")
    args, config, settings = load(p, argv)
    seed = config.planner.seed if args.seed is None else args.seed
    moves = config.planner.moves if args.moves is None else args.moves
    if moves < 0:
        p.exit(2, f"{prog}: --moves {moves} must be >= 0\n")
    with Node("planner", settings) as node:
        run(node, config, seed, moves)
    return 0
