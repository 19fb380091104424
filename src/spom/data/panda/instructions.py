"""Instruction sentences for SP-Panda's tasks, and which instructions contradict an episode.

Three lower-case paraphrases per task, in RT-1's style. Each scene names its own objects: push
and pick-and-place move a green cube, slide a green puck, stack a blue and a green cube, reach
moves only the gripper. An instruction swap gives a successful episode the sentence of a task
that cannot be true of it, by this rule: never a task whose sentences could describe the
episode (`_TRUE_OF` below: a pick-and-place success also has "the cube at the target" and the
gripper there; a push success may leave the gripper near the target; a stack success has a cube
on a target), so a swap names an object the scene does not have (the puck in a cube scene, a
cube in the reach or slide scene, two cubes where there is one), or, in reach's empty scene, any
object at all.
"""

from __future__ import annotations

import numpy as np

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "reach": ("move the gripper to the target", "reach for the target", "put the gripper on the target"),
    "push": ("push the cube to the target", "slide the cube over to the target", "shove the cube onto the target"),
    "slide": ("slide the puck to the target", "flick the puck onto the target", "send the puck sliding to the target"),
    "pick-and-place": ("pick up the cube and place it at the target", "lift the cube to the target",
                       "put the cube at the target"),
    "stack": ("stack the green cube on the blue cube", "put the green cube on top of the blue one",
              "place the blue cube at the target and stack the green one on it"),
}

# One more sentence per task, never drawn for train, valid or test (split test-paraphrase).
HELD_OUT_SENTENCES: dict[str, str] = {
    "reach": "bring the gripper over the target",
    "push": "nudge the cube onto the target",
    "slide": "glide the puck over to the target",
    "pick-and-place": "grab the cube and set it on the target",
    "stack": "set the green cube on top of the blue cube",
}

# Tasks whose sentences could be true of an episode of the key task (besides its own): never
# swapped in. Reach's scene has no object, slide's a puck, the others cubes.
_TRUE_OF = {
    "reach": set(),
    "push": {"reach", "pick-and-place"},  # the gripper may end near the target; the cube is at it
    "slide": {"reach"},  # to be safe: the gripper may pass near the target
    "pick-and-place": {"reach", "push"},  # the gripper holds the cube at the target
    "stack": {"reach", "push", "pick-and-place"},  # a cube at a target, the gripper above it
}


def swap_candidates(task: str, pool=None) -> list[str]:
    """The tasks whose instructions are false of any `task` episode: from `pool` (the build's
    tasks) where it has some, else from all tasks."""
    similar = _TRUE_OF[task] | {task}
    return sorted(t for t in (pool or ()) if t not in similar) or sorted(t for t in INSTRUCTIONS if t not in similar)


def swap_task(task: str, pool, rng: np.random.Generator) -> str:
    """The task whose instruction replaces `task`'s in an instruction swap."""
    candidates = swap_candidates(task, pool)
    return candidates[int(rng.integers(len(candidates)))]
