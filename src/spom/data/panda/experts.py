"""Scripted experts for panda-gym's tasks in end-effector control: observation → action.

An action moves the end effector by 0.05 m per unit per step (clipped to [-1, 1]) and, where
the gripper is free, changes the fingers' width by 0.2 per unit (+1 opens). Experts read only
the observation (so `wrong_target` can displace what they see) and keep a phase for the
grasping tasks; a new expert is made for every rollout.
"""

from __future__ import annotations

import numpy as np

GRASP_LIFT = 0.06  # height above an object the gripper approaches from (m)


def _move(ee, target, gain: float = 1.0) -> np.ndarray:
    return np.clip(gain * (np.asarray(target) - ee) / 0.05, -1.0, 1.0)


def _move_damped(ee, vel, target, gain: float = 0.6, damping: float = 0.5) -> np.ndarray:
    """A gentler move that brakes on the arm's own velocity (m/s; a step is 0.04 s)."""
    return np.clip((gain * (np.asarray(target) - ee) - damping * 0.04 * np.asarray(vel)) / 0.05, -1.0, 1.0)


def parse(obs: dict, gripper: bool) -> tuple[np.ndarray, float, list, np.ndarray]:
    """End-effector position, fingers' width, the objects' positions, the goal."""
    o = obs["observation"]
    ee, k = o[:3].astype(float), 7 if gripper else 6
    width = float(o[6]) if gripper else 0.0
    objects = [o[i:i + 3].astype(float) for i in range(k, len(o), 12)]
    return ee, width, objects, obs["desired_goal"].astype(float)


class Reach:
    gripper = False

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        ee, _, _, goal = parse(obs, False)
        return _move(ee, goal)


class Push:
    """Go behind the object (seen from the goal) above it, come down, push along the line."""

    gripper = False
    speed = 0.25  # share of the arm's top speed while pushing
    contact = 0.03  # end effector to object centre while pushing (m)
    start = 0.06  # ... where it comes down, clear of the object

    def __init__(self):
        self.pushing, self.axis = False, None

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        ee, _, (obj, *_), goal = parse(obs, False)
        vel = obs["observation"][3:6].astype(float)
        d, dist = self.direction(obj, goal)
        rel = ee[:2] - obj[:2]
        along = rel @ d
        perp = rel - along * d
        behind = obj[:2] - d * self.start
        off = np.linalg.norm(perp)
        self.pushing = along < -0.015 and ee[2] < 0.035 and off < (0.03 if self.pushing else 0.015)
        if self.pushing:  # in place: push
            step = self.push_step(obs, dist)
            onto = obj[:2] - d * self.contact - ee[:2]
            onto -= max(0.0, onto @ d) * d  # onto the line, not faster along it
            move = d * step + 0.4 * onto - 0.02 * vel[:2]  # braking on the arm's speed
            move *= min(1.0, 0.03 / max(np.linalg.norm(move), 1e-9))
            return np.clip(np.r_[move, 0.015 - ee[2]] / 0.05, -1, 1)
        if np.linalg.norm(ee[:2] - behind) < 0.02 and (np.linalg.norm(vel[:2]) < 0.15 or ee[2] < 0.05):
            return _move_damped(ee, vel, np.r_[behind, 0.015])  # above the start: come down
        if ee[2] < 0.06 and np.linalg.norm(rel) < 0.045:
            return _move_damped(ee, vel, np.r_[ee[:2] - 0.3 * perp, 0.08])  # lift first, clear of the object
        return _move_damped(ee, vel, np.r_[behind, 0.08])

    def push_step(self, obs: dict, dist: float) -> float:
        return min(self.speed * 0.05, 0.5 * dist) if dist > 0.005 else 0.0

    def direction(self, obj, goal) -> tuple[np.ndarray, float]:
        """Push along one axis at a time, face on (a cube pushed on its edge slides off the
        finger): the axis of the larger error until its error is within 1 cm."""
        err = goal[:2] - obj[:2]
        if self.axis is None or abs(err[self.axis]) < 0.01:
            self.axis = int(np.argmax(np.abs(err)))
        d = np.zeros(2)
        d[self.axis] = np.sign(err[self.axis]) or 1.0
        return d, abs(err[self.axis])


class Slide(Push):
    """Push the puck until, sliding on, it would stop at the goal; then back off."""

    decel = 0.5  # m/s² the puck loses to friction (measured)

    def __init__(self):
        super().__init__()
        self.released = False

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        ee, _, (obj, *_), goal = parse(obs, False)
        o = obs["observation"]
        vel = o[6 + 6:6 + 9].astype(float)[:2]
        to_goal = goal[:2] - obj[:2]
        dist = np.linalg.norm(to_goal)
        speed = float(vel @ (to_goal / max(dist, 1e-6)))
        if not self.released and speed > 0 and speed ** 2 / (2 * self.decel) >= dist:
            self.released = True
        if self.released:
            if np.linalg.norm(vel) < 0.02 and dist > 0.03:
                self.released = False  # stopped short: push again
            else:
                return _move(ee, np.r_[ee[:2], 0.1])  # back off upwards
        return super().__call__(obs, t)

    def push_step(self, obs: dict, dist: float) -> float:
        return 0.05  # full speed: the puck must slide


class PickAndPlace:
    """Open, come down over the object, close, carry it to the goal and hold it there."""

    gripper = True

    def __init__(self):
        self.phase, self.closing = "approach", 0

    def pick(self, ee, width, obj) -> np.ndarray | None:
        """An action while the object is not yet held, else None."""
        if self.phase == "approach":
            above = np.r_[obj[:2], obj[2] + GRASP_LIFT]
            if np.linalg.norm(ee[:2] - obj[:2]) < 0.01 and ee[2] < obj[2] + GRASP_LIFT + 0.02:
                self.phase = "descend"
            else:
                return np.r_[_move(ee, above), 1.0]
        if self.phase == "descend":
            if np.linalg.norm(ee - obj) < 0.01:
                self.phase, self.closing = "close", 0
            else:
                return np.r_[_move(ee, obj), 1.0]
        if self.phase == "close":
            self.closing += 1
            if self.closing > 5:
                self.phase = "carry"
            return np.r_[_move(ee, obj), -1.0]
        if np.linalg.norm(ee - obj) > 0.03:  # lost it
            self.phase = "approach"
            return np.r_[_move(ee, np.r_[ee[:2], obj[2] + GRASP_LIFT]), 1.0]
        return None

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        ee, width, (obj, *_), goal = parse(obs, True)
        action = self.pick(ee, width, obj)
        if action is not None:
            return action
        # lift before travelling so the object clears the table
        if np.linalg.norm(obj[:2] - goal[:2]) > 0.02 and ee[2] < 0.05:
            return np.r_[_move(ee, np.r_[ee[:2], 0.08]), -1.0]
        return np.r_[_move(ee, goal), -1.0]


class Stack(PickAndPlace):
    """Place the first cube at its target, release and rise, then the second on top of it."""

    def __init__(self):
        super().__init__()
        self.cube = 0
        self.releasing = 0

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        ee, width, objects, goal = parse(obs, True)
        obj, target = objects[self.cube], goal[3 * self.cube:3 * self.cube + 3]
        if self.releasing:
            self.releasing += 1
            if self.releasing > 12:
                if self.cube == 0:
                    self.cube, self.phase, self.releasing = 1, "approach", 0
                else:  # done: stay clear above
                    return np.r_[_move(ee, np.r_[ee[:2], target[2] + 0.12]), 1.0]
            return np.r_[_move(ee, np.r_[ee[:2], target[2] + 0.12]) if self.releasing > 3 else np.zeros(3), 1.0]
        action = self.pick(ee, width, obj)
        if action is not None:
            return action
        over = np.r_[target[:2], target[2] + 0.04]
        if np.linalg.norm(obj[:2] - target[:2]) > 0.01:
            if ee[2] < target[2] + 0.05:  # carry high enough to pass over the other cube
                return np.r_[_move(ee, np.r_[ee[:2], target[2] + 0.08]), -1.0]
            return np.r_[_move(ee, np.r_[target[:2], max(ee[2], target[2] + 0.06)]), -1.0]
        if np.linalg.norm(obj[:2] - target[:2]) < 0.01 and obj[2] - target[2] < 0.012:
            self.releasing = 1
            return np.r_[np.zeros(3), 1.0]
        held = ee - obj  # where in the grip the cube sits
        return np.r_[_move(ee, (target if np.linalg.norm(obj[:2] - target[:2]) < 0.01 else over) + held), -1.0]


EXPERTS = {"reach": Reach, "push": Push, "slide": Slide, "pick-and-place": PickAndPlace, "stack": Stack}
