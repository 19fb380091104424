"""The demo's recipe: how much it builds and trains (spom.demo runs it).

Torch-free, so that `spom demo --help` can print these defaults without loading a model stack.
"""

from __future__ import annotations

# 2,000 rather than 1,200 episodes: test +1.7 and instruction swaps +8 at 1,600, test +1.6 more at
# 2,000 (README "More episodes at the coarse grid", "Two thousand episodes")
EPISODES = 2000
SEEDS = (0, 1, 2)
HELDOUT_CAMERAS = ("corner2", "corner3")  # test-camera: the test episodes from cameras training never sees
# Each training rollout is also seen from one camera drawn around the table (never near the
# held-out ones): 26-30 points on unseen cameras (README). Two views of 1,400 rollouts: 24
# epochs do what 30 do there (6 seeds each), the steps of 30 on 1,600 episodes.
ORBIT_VIEWS = 1
EPOCHS = 24
# The sanity models (what the after image alone and the instruction alone give) train on each
# rollout's own view: an orbit copy adds nothing to the instruction alone, and the two views
# would double a third of the demo's training time.
SANITY = ("after_only", "instruction_only")
PANDA_SHARE = 8  # test-platform: one SP-Panda rollout per 8 SP-MW episodes (250 for the demo's 2,000)
