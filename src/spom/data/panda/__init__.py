"""SP-Panda: a success-prediction dataset of real panda-gym 3 rollouts (Franka Panda on
PyBullet, rendered with PyBullet's CPU TinyRenderer), in the SP-RT-1 layout (docs/data.md): a
second simulator platform next to SP-MW, to train on one and test zero-shot on the other.

Every episode is one scripted-expert rollout of one task, rendered before and after from one
fixed named camera. Labels are panda-gym's own `info["is_success"]` at the last step, never
our geometry:
- success: the expert runs until panda-gym reports success, then a few more steps; kept only
  if success still holds at the end;
- policy failures (`failures`: early_stop, noisy_policy, wrong_target, dropped_object), kept
  only if panda-gym reports failure at the end;
- `instruction_swap`: a successful rollout given another task's instruction that names an
  object the scene lacks (`instructions`); label False.

Modules: `sim` (the simulator: rollouts, rendering, cameras), `experts` (scripted experts),
`failures` (the failure modes), `instructions` (sentences, swaps), `builder` (the plan, the
workers, build_panda).
"""

from spom.data.build import FAILURE_MODES, rollout_seed
from spom.data.panda.builder import DEFAULT_CAMERA, DEFAULT_TASKS, RECIPE_VERSION, build_panda
from spom.data.panda.experts import EXPERTS
from spom.data.panda.failures import POLICY_FAILURES, Actor
from spom.data.panda.instructions import INSTRUCTIONS, swap_task
from spom.data.panda.sim import CAMERAS, TASKS, Rollout, TaskEnv

__all__ = ["build_panda", "DEFAULT_TASKS", "DEFAULT_CAMERA", "CAMERAS", "TASKS", "EXPERTS", "FAILURE_MODES",
           "POLICY_FAILURES", "INSTRUCTIONS", "RECIPE_VERSION", "rollout_seed", "swap_task", "Actor",
           "Rollout", "TaskEnv"]
