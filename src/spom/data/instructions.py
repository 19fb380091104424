"""Instruction sentences for Meta-World tasks, and which instructions contradict an episode.

Sentences are short and lower-case, in the style of RT-1's ("open the drawer"). Every task has
several paraphrases. An instruction swap (docs/data.md) gives a successful episode another task's
instruction; it must then be false for what the robot did, so a swap prefers the antonym task
that shares the scene (drawer-open ↔ drawer-close) and never picks a task whose sentences would
also describe the episode (pressing "the button" on the coffee machine is pressing a button).
"""

from __future__ import annotations

import numpy as np

# Keyed by Meta-World v3 task name without the "-v3" suffix. Tasks outside the default build
# are listed too: their sentences serve as antonyms and for held-out (zero-shot) builds.
INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "drawer-open": ("open the drawer", "pull the drawer open", "pull out the drawer"),
    "drawer-close": ("close the drawer", "push the drawer shut", "push the drawer in"),
    "door-open": ("open the door", "pull the door open", "swing the door open"),
    "door-close": ("close the door", "push the door shut", "swing the door closed"),
    "window-open": ("open the window", "slide the window open", "push the window open"),
    "window-close": ("close the window", "slide the window shut", "slide the window closed"),
    "faucet-open": ("turn on the faucet", "open the faucet", "turn the faucet on"),
    "faucet-close": ("turn off the faucet", "close the faucet", "turn the faucet off"),
    "door-lock": ("lock the door", "turn the lock to lock the door", "rotate the lock down"),
    "door-unlock": ("unlock the door", "turn the lock to unlock the door", "rotate the lock up"),
    "coffee-push": ("push the mug under the coffee machine", "slide the cup to the coffee machine",
                    "move the mug under the coffee machine"),
    "coffee-pull": ("pull the mug away from the coffee machine",
                    "slide the cup away from the coffee machine",
                    "move the mug out from under the coffee machine"),
    "coffee-button": ("press the coffee machine button", "push the button on the coffee machine",
                      "start the coffee machine"),
    "plate-slide": ("slide the plate into the goal", "push the plate into the goal",
                    "put the plate in the goal"),
    "plate-slide-back": ("slide the plate out of the goal", "pull the plate out of the goal",
                         "take the plate out of the goal"),
    "plate-slide-side": ("slide the plate sideways into the goal",
                         "push the plate into the goal from the side",
                         "put the plate in the goal from the side"),
    "plate-slide-back-side": ("slide the plate sideways out of the goal",
                              "pull the plate out of the goal to the side",
                              "take the plate out of the goal from the side"),
    "button-press-topdown": ("press the button down", "push the button from above",
                             "press down on the button"),
    "button-press": ("press the button", "push the button in", "press the button from the front"),
    "dial-turn": ("turn the dial", "rotate the dial", "spin the dial around"),
    "hammer": ("hammer the nail in", "drive the nail with the hammer",
               "use the hammer to hit the nail"),
    "pick-place": ("pick up the puck and place it at the target", "lift the puck to the target",
                   "put the puck at the target"),
    "push": ("push the puck to the target", "slide the puck to the target",
             "shove the puck onto the target"),
    "shelf-place": ("put the block on the shelf", "place the cube on the shelf",
                    "move the block onto the shelf"),
    "bin-picking": ("move the block to the other bin", "put the cube in the other bin",
                    "transfer the block into the empty bin"),
    "assembly": ("put the ring on the peg", "place the ring onto the peg",
                 "slide the ring down the peg"),
    "disassemble": ("take the ring off the peg", "remove the ring from the peg",
                    "lift the ring off the peg"),
    "stick-push": ("push the bottle with the stick", "use the stick to push the bottle",
                   "push the bottle using the stick"),
    "stick-pull": ("pull the bottle with the stick", "use the stick to pull the bottle",
                   "pull the bottle using the stick"),
    "peg-unplug-side": ("unplug the peg", "pull the peg out of the hole",
                        "remove the peg from the hole"),
    "peg-insert-side": ("insert the peg into the hole", "plug the peg in",
                        "push the peg into the hole"),
    "handle-pull-side": ("pull the handle up", "lift the handle", "pull up the handle"),
    "handle-press-side": ("press the handle down", "push the handle down", "push down the handle"),
    "basketball": ("put the ball in the hoop", "dunk the basketball",
                   "drop the ball into the basket"),
    "sweep": ("sweep the puck off the table", "push the puck off the edge of the table",
              "brush the puck off the table"),
    "pick-out-of-hole": ("pick the puck out of the hole", "lift the puck out of the hole",
                         "take the puck out of the hole"),
}

# One more sentence per task, never drawn for train, valid or test: the split test-paraphrase
# asks each test episode again in these words, which training never read (docs/data.md).
HELD_OUT_SENTENCES: dict[str, str] = {
    "drawer-open": "slide the drawer out",
    "drawer-close": "slide the drawer closed",
    "door-open": "pull open the door",
    "door-close": "shut the door",
    "window-open": "move the window to the open position",
    "window-close": "move the window to the closed position",
    "faucet-open": "twist the faucet handle to turn the water on",
    "faucet-close": "twist the faucet handle to turn the water off",
    "door-lock": "set the door lock to locked",
    "door-unlock": "set the door lock to unlocked",
    "coffee-push": "place the mug beneath the coffee machine",
    "coffee-pull": "draw the mug back from the coffee machine",
    "coffee-button": "hit the button of the coffee machine",
    "plate-slide": "get the plate into the goal",
    "plate-slide-back": "get the plate out of the goal",
    "plate-slide-side": "get the plate into the goal sideways",
    "plate-slide-back-side": "get the plate out of the goal sideways",
    "button-press-topdown": "push down on the button from the top",
    "button-press": "push the button straight in",
    "dial-turn": "twist the dial",
    "hammer": "knock the nail in with the hammer",
    "pick-place": "grab the puck and set it on the target",
    "push": "nudge the puck onto the target",
    "shelf-place": "set the block on the shelf",
    "bin-picking": "carry the block over to the other bin",
    "assembly": "fit the ring over the peg",
    "disassemble": "pull the ring up off the peg",
    "stick-push": "push the bottle along with the stick",
    "stick-pull": "drag the bottle toward you with the stick",
    "peg-unplug-side": "draw the peg out of the hole",
    "peg-insert-side": "put the peg in the hole",
    "handle-pull-side": "raise the handle",
    "handle-press-side": "lower the handle",
    "basketball": "shoot the ball through the hoop",
    "sweep": "knock the puck off the table",
    "pick-out-of-hole": "get the puck out of the hole",
}

# Pairs that share a scene and undo each other (real Meta-World v3 tasks).
_ANTONYM_PAIRS = (
    ("drawer-open", "drawer-close"),
    ("door-open", "door-close"),
    ("window-open", "window-close"),
    ("faucet-open", "faucet-close"),
    ("door-lock", "door-unlock"),
    ("coffee-push", "coffee-pull"),
    ("plate-slide", "plate-slide-back"),
    ("plate-slide-side", "plate-slide-back-side"),
    ("assembly", "disassemble"),
    ("stick-push", "stick-pull"),
    ("peg-insert-side", "peg-unplug-side"),
    ("handle-pull-side", "handle-press-side"),
)
ANTONYMS: dict[str, str] = {**dict(_ANTONYM_PAIRS), **{b: a for a, b in _ANTONYM_PAIRS}}

# Tasks whose sentences could also be true of each other's episodes: never swapped for one
# another (an antonym is still allowed).
_SIMILAR = (
    {"button-press", "button-press-topdown", "coffee-button"},
    {"push", "pick-place", "sweep"},
    {"plate-slide", "plate-slide-side", "plate-slide-back", "plate-slide-back-side"},
    {"dial-turn", "faucet-open", "faucet-close", "door-lock", "door-unlock"},
    {"peg-unplug-side", "pick-out-of-hole"},
    {"shelf-place", "bin-picking"},
)

# Share of instruction swaps that use the antonym when the task has one.
ANTONYM_SHARE = 0.75


def paraphrase(task: str, rng: np.random.Generator, sentences: dict | None = None) -> str:
    """One of the task's sentences (in `sentences`, default Meta-World's), picked by rng."""
    options = (sentences or INSTRUCTIONS)[task]
    return options[int(rng.integers(len(options)))]


def swap_task(task: str, pool, rng: np.random.Generator) -> str:
    """The task whose instruction replaces `task`'s in an instruction swap.

    Mostly the antonym; otherwise a task from `pool` (the build's tasks, else all known tasks)
    whose sentences cannot describe a `task` episode.
    """
    if task in ANTONYMS and rng.random() < ANTONYM_SHARE:
        return ANTONYMS[task]
    similar = set().union(*(g for g in _SIMILAR if task in g), {task})
    candidates = sorted(t for t in pool if t not in similar) or \
        sorted(t for t in INSTRUCTIONS if t not in similar)
    return candidates[int(rng.integers(len(candidates)))]
