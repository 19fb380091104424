"""SP-MW's failure modes: the scripted expert degraded so that its rollout may fail.

Policy failures (the builder keeps a rollout only if Meta-World reports failure at its end):
`early_stop` (the expert stops part of the way), `noisy_policy` (strong temporally correlated
action noise), `wrong_target` (the expert sees the object and goal displaced). The fourth mode,
`instruction_swap`, leaves the rollout alone and gives a successful one another task's
instruction.
"""

from __future__ import annotations

import numpy as np

from spom.data.build import FAILURE_MODES
from spom.data.metaworld.sim import TaskEnv
from spom.data.simulated import Rollout, early_stop_rollout, noisy, target_shift

POLICY_FAILURES = FAILURE_MODES[1:]



class Actor:
    """The scripted expert, optionally degraded into one of the policy failure modes."""

    def __init__(self, policy, mode: str | None = None, rng=None, stop_at: int | None = None):
        self.policy, self.mode, self.rng, self.stop_at = policy, mode, rng, stop_at
        self.noise = np.zeros(3)
        self.grab = -1.0
        if mode == "wrong_target":
            self.shift = target_shift(rng)

    def __call__(self, obs: np.ndarray, t: int) -> np.ndarray:
        if self.mode == "early_stop" and t >= self.stop_at:
            return np.array([0.0, 0.0, 0.0, self.grab])  # stand still, keep the grip
        if self.mode == "wrong_target":
            obs = obs.copy()
            # first object's position (current and previous frame) and the goal
            for i in (4, 22, 36):
                obs[i:i + 3] += self.shift
        action = np.array(self.policy.get_action(obs), dtype=np.float64)
        self.grab = action[3]
        if self.mode == "noisy_policy":
            noisy(action, self.noise, self.rng)
        return np.clip(action, -1.0, 1.0)


def degraded_rollout(env: TaskEnv, seed: int, mode: str, rng: np.random.Generator) -> Rollout | None:
    """The rollout of `seed` under a policy failure mode, which Meta-World may still call a
    success; None where early_stop has nothing to stop short of (the expert never succeeds)."""
    if mode != "early_stop":
        return env.rollout(seed, Actor(env.policy, mode, rng))
    return early_stop_rollout(env, seed, rng, lambda stop: Actor(env.policy) if stop is None
                              else Actor(env.policy, mode, rng, stop))
