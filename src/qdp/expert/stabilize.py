"""Stabilize: press the tabletop into the fixture corner."""

from __future__ import annotations

from enum import Enum, auto

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.transforms import quat_to_mat, rot_z, wrap_angle, yaw_of
from qdp.expert.machine import R_DOWN, SkillMachine, pose_of


class Stabilize(SkillMachine):
    """Push the tabletop into the fixture corner by pressing on it from above: the closed
    fingertips come down on its face near the centre and press (about 10 N), the wrist turns
    to square it with the walls, then the hand drags it into the corner, where the walls stop
    it. The hand stays above the tabletop the whole time, so standing legs are never touched by
    it; the tabletop itself would sweep over any leg standing between it and the corner, so the
    drag goes straight when that path is clear and otherwise along whichever L-shaped route (x
    first, or y first) keeps the most room from the legs (:func:`drag_route`).
    """

    class Phase(Enum):
        RISE = auto()
        ABOVE = auto()
        PRESS = auto()
        TURN = auto()
        DRAG = auto()
        SETTLE = auto()
        LIFT = auto()
        DONE = auto()

    _route: list[np.ndarray] | tuple = ()  # the drag's remaining waypoints (hand goals), set at TURN's end

    def _top(self, obs) -> np.ndarray:
        return pose_of(obs["parts"][self.part])

    def _press_z(self, obs) -> float:
        T = self._top(obs)
        face = T[2, 3] + self.spec.parts[self.part].half_extents[1]
        return face - self.cfg.stabilize.press_depth + self.cfg.pad_below_tcp

    def update(self, obs: dict) -> None:
        Ph, c = self.Phase, self.cfg.stabilize
        ee = obs["robot"]["ee_pos"]
        R_now = quat_to_mat(obs["robot"]["ee_quat"])
        T = self._top(obs)
        tgt = obs["stabilize_target"]
        if self.phase is None:
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], R_now, 1.0, noisy=True)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            if P.stabilized(self.spec, P.scene_state_from_obs(obs)):
                self._finish(obs)
                return
            # Press point: the tabletop's centre (solid; the holes are near the corners).
            self._psi = float(wrap_angle(yaw_of(T[:3, :3]), np.pi / 2))
            yaw = yaw_of(R_now @ R_DOWN.T)
            self._yaw0 = float(yaw + wrap_angle(0.0 - yaw, np.pi / 2))  # any square tool yaw
            self._R0 = rot_z(self._yaw0) @ R_DOWN
            self._enter(Ph.ABOVE, [T[0, 3], T[1, 3], self.cfg.safe_z], self._R0, 1.0, timeout=c.above_timeout, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            self._enter(Ph.PRESS, [T[0, 3], T[1, 3], self._press_z(obs)], self._R0, 1.0, timeout=c.press_timeout,
                        threshold=c.press_depth + c.press_slack)
        elif self.phase == Ph.PRESS and self._phase_over(obs):
            # Turn the wrist by the tabletop's yaw error: the pressed fingertips turn it.
            self._enter(Ph.TURN, [T[0, 3], T[1, 3], self._press_z(obs)], rot_z(self._yaw0 - self._psi) @ R_DOWN, 1.0,
                        timeout=c.turn_timeout, threshold=c.press_depth + c.press_slack)
        elif self.phase == Ph.TURN and self._phase_over(obs):
            # Drag: move the pressed point by the offsets that bring the tabletop's centre to
            # the corner pose, plus a little overshoot into both walls (by a waypoint when the
            # straight path would sweep the tabletop over a standing leg).
            route = drag_route(self.spec, obs["parts"], self.part, tgt[:2] + c.overshoot, c.route_clearance)
            self._route = [np.array([ee[0] + w[0] - T[0, 3], ee[1] + w[1] - T[1, 3], self._press_z(obs)]) for w in route]
            self._enter(Ph.DRAG, self._route.pop(0), R_now, 1.0, timeout=c.drag_timeout, threshold=0.0, speed=c.drag_speed)
        elif self.phase == Ph.DRAG:
            done = np.linalg.norm(T[:2, 3] - tgt[:2]) < c.at_corner
            reached = self.k > c.stall_after and np.linalg.norm(ee[:2] - self.goal.pos[:2]) < c.stall_distance
            if self._route and not done and (reached or self._timed_out()):
                self._enter(Ph.DRAG, self._route.pop(0), R_now, 1.0, timeout=c.drag_timeout, threshold=0.0,
                            speed=c.drag_speed)
            elif done or self._timed_out() or reached:
                self._route = []
                self._enter(Ph.SETTLE, ee, R_now, 1.0, timeout=c.settle_steps, threshold=0.0)
        elif self.phase == Ph.SETTLE and self._timed_out():
            self._enter(Ph.LIFT, [ee[0], ee[1], self.cfg.safe_z], R_now, 1.0, timeout=c.lift_timeout)
        elif self.phase == Ph.LIFT and self._phase_over(obs):
            if P.stabilized(self.spec, P.scene_state_from_obs(obs)):
                self._finish(obs)
                return
            self.retries += 1
            if self.retries > self.cfg.max_retries:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, 1.0)
                return
            self.phase = Ph.RISE  # plan another press-turn-drag from where it is now
            self.k = self.goal.timeout

    def _finish(self, obs) -> None:
        self._enter(self.Phase.DONE, obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), 1.0)
        self.finished = True


def drag_route(spec, parts: np.ndarray, top: int, goal: np.ndarray, clearance: float) -> list[np.ndarray]:
    """Waypoints ``[(2,), ...]`` of the tabletop's centre from where it is to ``goal`` (world xy, m):
    ``[goal]`` when the straight drag keeps ``clearance`` from every leg standing outside the
    tabletop, else the route among straight, x-then-y and y-then-x whose swept tabletop (a disc
    of its half diagonal) comes least close to those legs (each a disc of its own half
    diagonal). Legs over the tabletop (inserted, screwed) move with it and do not count."""
    T = pose_of(parts[top])
    start = T[:2, 3]
    hx, hz = spec.parts[top].half_extents[0], spec.parts[top].half_extents[2]
    r_top = float(np.hypot(hx, hz))
    R = T[:2, :2]
    obstacles = []
    for i in range(len(parts)):
        if i == top:
            continue
        p = pose_of(parts[i])[:2, 3]
        local = R.T @ (p - start)
        if abs(local[0]) <= hx and abs(local[1]) <= hz:  # over the tabletop: carried along
            continue
        he = spec.parts[i].half_extents
        obstacles.append((p, float(np.hypot(he[0], he[2]))))

    def room(points: list[np.ndarray]) -> float:
        best = np.inf
        for a, b in zip(points[:-1], points[1:]):
            ab = b - a
            L2 = float(ab @ ab)
            for q, r in obstacles:
                t = 0.0 if L2 == 0.0 else float(np.clip((q - a) @ ab / L2, 0.0, 1.0))
                best = min(best, float(np.linalg.norm(a + t * ab - q)) - r_top - r)
        return best

    routes = [[goal], [np.array([goal[0], start[1]]), goal], [np.array([start[0], goal[1]]), goal]]
    if room([start] + routes[0]) >= clearance:
        return routes[0]
    return max(routes, key=lambda r: room([start] + r))
