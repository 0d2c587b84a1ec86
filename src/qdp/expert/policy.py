"""The scripted expert as a :class:`~qdp.policies.base.Policy`, the assembly-order generator
and the task's query sequence."""

from __future__ import annotations

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.expert.config import ExpertConfig, for_robot
from qdp.expert.grasp import Grasp
from qdp.expert.grasp_geometry import CLEARANCE_WANTED, grasp_room
from qdp.expert.insert import Insert
from qdp.expert.machine import SkillMachine
from qdp.expert.screw import Screw
from qdp.expert.stabilize import Stabilize
from qdp.sim.robots import RobotSpec, get_robot

MACHINES: dict[Skill, type[SkillMachine]] = {
    Skill.STABILIZE: Stabilize, Skill.GRASP: Grasp, Skill.INSERT: Insert, Skill.SCREW: Screw,
}


def random_assembly_order(spec: FurnitureSpec, rng: np.random.Generator,
                          assembled: dict[int, int] | None = None,
                          parts: np.ndarray | None = None, tries: int = 50) -> list[tuple[int, int]]:
    """A random executable order: ``[(leg id, hole id), ...]`` for the task's target legs.

    Any leg fits any hole; legs and holes already used in ``assembled`` are excluded. Given
    the scene's ``parts`` poses (``(P, 7)``), orders are drawn until one is *executable* by
    the gripper (:func:`order_executable`: each leg, when its turn comes, can be closed on
    without the fingers sweeping into a leg still standing beside it), at most ``tries``
    times; if none is, the first draw is returned (so a one-leg task draws exactly as without
    ``parts``).
    """
    assembled = assembled or {}
    legs = [spec.part_id(n) for n in spec.targets if spec.part_id(n) not in assembled]
    holes = [j for j in range(spec.n_contacts) if j not in assembled.values()]
    if len(holes) < len(legs):
        raise ValueError(f"{len(legs)} legs to assemble but only {len(holes)} free holes")
    first = None
    for _ in range(tries if parts is not None else 1):
        order_legs = list(rng.permutation(legs))
        order_holes = list(rng.permutation(holes))[: len(legs)]
        order = [(int(i), int(j)) for i, j in zip(order_legs, order_holes)]
        first = first or order
        if parts is None or order_executable(spec, parts, order, assembled):
            return order
    return first


def order_executable(spec: FurnitureSpec, parts: np.ndarray, order: list[tuple[int, int]],
                     assembled: dict[int, int] | None = None) -> bool:
    """Whether every leg of ``order``, when its turn comes (the legs before it gone, the
    tabletop and assembled legs out of the way in the fixture corner), leaves the closing
    fingers :data:`~qdp.expert.grasp_geometry.CLEARANCE_WANTED` of room from the legs still standing."""
    gone = {spec.part_id(spec.base)} | set((assembled or {}).keys())
    for leg, _ in order:
        if grasp_room(spec, parts, leg, skip=gone) < CLEARANCE_WANTED:
            return False
        gone.add(leg)
    return True


def task_queries(spec: FurnitureSpec, order: list[tuple[int, int]], stabilize: bool = True) -> list[Query]:
    """The query sequence of a task: stabilize, then grasp / insert / screw per leg."""
    base = spec.part_id(spec.base)
    out = [Query(Skill.STABILIZE, base, NO_CONTACT)] if stabilize else []
    for leg, hole in order:
        out += [Query(Skill.GRASP, leg, NO_CONTACT), Query(Skill.INSERT, leg, hole), Query(Skill.SCREW, leg, hole)]
    return out


class ExpertPolicy:
    """The finite-state-machine expert behind the policy interface.

    Args:
        spec: the furniture.
        config: expert tuning.
        seed: seeds the expert's own noise (independent of the environment's).
        noise: apply FurnitureBench's goal and insertion noise (off for a clean baseline).
        robot: the robot's registry name or spec: its pads' reach below the tool centre and its
            wrist joint's range set ``config.pad_below_tcp`` and ``config.screw.q7_limit``.
    """

    def __init__(self, spec: FurnitureSpec, config: ExpertConfig = ExpertConfig(), seed: int = 0, noise: bool = True,
                 robot: str | RobotSpec = "panda"):
        self.robot = get_robot(robot) if isinstance(robot, str) else robot
        config = for_robot(config, self.robot)
        self.spec, self.config = spec, config
        self.seed, self.noise = seed, noise
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        self._insert_noise = bool(self.noise and self.rng.random() < self.config.insert_noise_prob)
        self._query: Query | None = None
        self.machine: SkillMachine | None = None

    def _machine_for(self, query: Query) -> SkillMachine:
        cfg = self.config
        if not self.noise:
            cfg = ExpertConfig(**{**cfg.__dict__, "target_noise_pos": 0.0, "target_noise_rot": 0.0})
        cls = MACHINES[Skill(query.skill)]
        return cls(self.spec, query.part, query.contact, cfg, self.rng,
                   action_noise=self._insert_noise and query.skill == Skill.INSERT)

    def act(self, obs: dict, query: Query) -> np.ndarray:
        if query != self._query or self.machine is None:
            self._query = query
            self.machine = self._machine_for(query)
        return self.machine.step(obs)

    def done(self, obs: dict, query: Query) -> bool:
        return self.machine is not None and query == self._query and self.machine.finished

    @property
    def phase(self) -> str:
        return "" if self.machine is None or self.machine.phase is None else self.machine.phase.name.lower()
