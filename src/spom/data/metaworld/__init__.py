"""SP-MW: a success-prediction dataset of real Meta-World v3 rollouts, in the SP-RT-1 layout
(docs/data.md).

Every episode is one scripted-expert rollout of one task, rendered before and after. Labels are
Meta-World's own `info["success"]` at the last step, never our geometry:
- success: the expert runs until Meta-World reports success, then a few more steps; kept only
  if success still holds at the end;
- policy failures (`failures`), kept only if Meta-World reports failure at the end;
- `instruction_swap`: a successful rollout given another task's instruction (preferably the
  antonym sharing the scene), as in SP-RT-1; label False.

Modules: `sim` (the simulator: rollouts, rendering), `failures` (the failure modes), `builder`
(the plan, the workers, build_metaworld).
"""

from spom.data.build import FAILURE_MODES, rollout_seed
from spom.data.metaworld.builder import DEFAULT_HELDOUT_TASKS, DEFAULT_TASKS, RECIPE_VERSION, build_metaworld
from spom.data.metaworld.failures import POLICY_FAILURES, Actor
from spom.data.metaworld.sim import CAMERAS, Rollout, TaskEnv

__all__ = ["build_metaworld", "DEFAULT_TASKS", "DEFAULT_HELDOUT_TASKS", "CAMERAS", "FAILURE_MODES",
           "POLICY_FAILURES", "RECIPE_VERSION", "rollout_seed", "Actor", "Rollout", "TaskEnv"]
