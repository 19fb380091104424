"""SP-Panda's failure modes: the scripted expert degraded so that its rollout may fail.

Policy failures (the builder keeps a rollout only if panda-gym reports failure at its end):
`early_stop` (the expert stops part of the way and holds still), `noisy_policy` (strong
temporally correlated action noise), `wrong_target` (the expert sees the goal displaced),
`dropped_object` (pick-and-place, stack: the gripper opens while carrying a cube and the arm
holds still). `instruction_swap` leaves the rollout alone and gives a successful one another
task's instruction.
"""

from __future__ import annotations

import numpy as np

from spom.data.panda.sim import TaskEnv
from spom.data.simulated import HOLD_STEPS, Rollout, early_stop_rollout, noisy, target_shift

POLICY_FAILURES = ("early_stop", "noisy_policy", "wrong_target", "dropped_object")
DROP_TASKS = ("pick-and-place", "stack")  # tasks that carry an object in the gripper

DROP_AFTER = (2, 8)  # dropped_object: steps of carrying before the gripper opens


def modes_for(task: str) -> tuple:
    """The policy failure modes that apply to `task`."""
    return tuple(m for m in POLICY_FAILURES if m != "dropped_object" or task in DROP_TASKS)


class Actor:
    """The scripted expert (a new one per rollout), optionally degraded into a failure mode."""

    def __init__(self, expert, mode: str | None = None, rng=None, stop_at: int | None = None):
        self.expert, self.mode, self.rng, self.stop_at = expert, mode, rng, stop_at
        self.noise = np.zeros(3)
        self.grab = 0.0
        self.carried, self.dropped, self.end = 0, None, None
        if mode == "wrong_target":
            self.shift = target_shift(rng)
        if mode == "dropped_object":
            self.drop_after = int(rng.integers(*DROP_AFTER))

    def still(self, grab: float) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, grab][:3 + self.expert.gripper])

    def __call__(self, obs: dict, t: int) -> np.ndarray:
        if self.mode == "early_stop" and t >= self.stop_at:
            return self.still(self.grab)  # stand still, keep the grip
        if self.dropped is not None:
            return self.still(1.0)  # gripper open, arm still
        if self.mode == "wrong_target":
            goal = obs["desired_goal"].copy()
            goal += np.tile(self.shift, len(goal) // 3)
            obs = {**obs, "desired_goal": goal}
        action = np.array(self.expert(obs, t), dtype=np.float64)
        if self.expert.gripper:
            self.grab = action[3]
        if self.mode == "dropped_object" and getattr(self.expert, "phase", None) == "carry":
            self.carried += 1
            if self.carried > self.drop_after:
                self.dropped, self.end = t, t + HOLD_STEPS  # the rollout ends once objects settled
                return self.still(1.0)
        if self.mode == "noisy_policy":
            noisy(action, self.noise, self.rng)
        return np.clip(action, -1.0, 1.0)


def degraded_rollout(env: TaskEnv, seed: int, mode: str, rng: np.random.Generator) -> Rollout | None:
    """The rollout of `seed` under a policy failure mode, which panda-gym may still call a
    success; None where the mode has nothing to degrade (early_stop: the expert never
    succeeds; dropped_object: it never carries a cube)."""
    if mode == "dropped_object":
        actor = Actor(env.expert(), mode, rng)
        run = env.rollout(seed, actor)
        return run if actor.dropped is not None else None
    if mode != "early_stop":
        return env.rollout(seed, Actor(env.expert(), mode, rng))
    return early_stop_rollout(env, seed, rng, lambda stop: Actor(env.expert()) if stop is None
                              else Actor(env.expert(), mode, rng, stop))
