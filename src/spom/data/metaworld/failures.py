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
from spom.data.metaworld.sim import Rollout, TaskEnv

POLICY_FAILURES = FAILURE_MODES[1:]

HOLD_STEPS = 20  # an early-stopped arm holds still this long, so objects settle
STOP_FRACTION = (0.2, 0.8)  # early_stop: share of the expert's time to success that is run
NOISE_THETA, NOISE_SIGMA = 0.05, 0.3  # Ornstein-Uhlenbeck noise: ~20-step correlation, std ~1
NOISE_WEIGHT = 0.85  # noisy action = 15% expert + 85% noise (weaker noise is simply corrected)
TARGET_SHIFT = (0.10, 0.20)  # wrong_target: metres the object and goal are displaced in x-y


class Actor:
    """The scripted expert, optionally degraded into one of the policy failure modes."""

    def __init__(self, policy, mode: str | None = None, rng=None, stop_at: int | None = None):
        self.policy, self.mode, self.rng, self.stop_at = policy, mode, rng, stop_at
        self.noise = np.zeros(3)
        self.grab = -1.0
        if mode == "wrong_target":
            angle = rng.uniform(0, 2 * np.pi)
            self.shift = rng.uniform(*TARGET_SHIFT) * np.array([np.cos(angle), np.sin(angle), 0])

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
            self.noise += -NOISE_THETA * self.noise + NOISE_SIGMA * self.rng.standard_normal(3)
            action[:3] = (1 - NOISE_WEIGHT) * action[:3] + NOISE_WEIGHT * np.clip(self.noise, -1, 1)
        return np.clip(action, -1.0, 1.0)


def degraded_rollout(env: TaskEnv, seed: int, mode: str, rng: np.random.Generator) -> Rollout | None:
    """The rollout of `seed` under a policy failure mode, which Meta-World may still call a
    success; None where early_stop has nothing to stop short of (the expert never succeeds)."""
    if mode != "early_stop":
        return env.rollout(seed, Actor(env.policy, mode, rng))
    # stop part of the way the expert takes on this seed
    reference = env.rollout(seed, Actor(env.policy))
    if reference.first_success is None:
        return None
    stop = max(1, int(rng.uniform(*STOP_FRACTION) * reference.first_success))
    return env.rollout(seed, Actor(env.policy, mode, rng, stop), stop + HOLD_STEPS)
