"""The SP-Panda build: which episodes (the plan, shared with SP-MW: spom.data.build) and
panda-gym's hooks for making them (spom.data.simulated: rollouts with their labels, rendered, in
parallel workers).

Each episode is a pure function of (seed, episode index, options): its rollout seed, task, kind
and split are derived from them, and every reset starts from the same saved simulator state,
so parallel workers and resumed builds give the same bytes.
"""

from __future__ import annotations

from pathlib import Path

from spom.data.build import (MAX_EPISODES, Plan, check_frames, check_int, continuing, plan_episodes,
                             previous_build, resumable_build, rng)
from spom.data.panda.failures import DROP_TASKS, Actor, degraded_rollout, modes_for
from spom.data.instructions import paraphrase
from spom.data.panda.instructions import HELD_OUT_SENTENCES, INSTRUCTIONS, swap_task
from spom.data.panda.sim import CAMERAS, TASKS, TaskEnv, quiet_simulator, require_simulator
from spom.data.simulated import BuildOptions, EpisodeMaker, check_cameras, check_tasks, write_episodes
from spom.errors import SpomError

# Tasks whose scripted expert succeeds on >= 15 of 20 seeds (docs/data.md, SP-Panda).
DEFAULT_TASKS = ["reach", "pick-and-place"]
DEFAULT_CAMERA = "front"
RECIPE_VERSION = 1  # bumped when the same options would plan or make different episodes


def _plan(opts: BuildOptions, episodes: int) -> list[Plan]:
    return plan_episodes(opts.seed, episodes, opts.tasks, opts.cameras)


def planned_mode(opts: BuildOptions, plan: Plan) -> str:
    """The failure mode a plan's kind stands for: on the tasks that carry a cube, half the
    wrong_target plans (seeded per episode) drop it instead."""
    if plan.kind == "wrong_target" and plan.task in DROP_TASKS and rng(opts.seed, 8, plan.index).random() < 0.5:
        return "dropped_object"
    return plan.kind


class _EpisodeMaker(EpisodeMaker):
    """SP-Panda's hooks: panda-gym envs, the scripted experts, the degraded experts, SP-Panda's
    sentences, TinyRenderer frames from fixed cameras."""

    source = "panda-gym"

    def new_env(self, task: str) -> TaskEnv:
        return TaskEnv(task, self.opts.size)

    def make(self, plan: Plan) -> list[dict]:
        # A new simulation per episode (0.06-0.2 s): restoring PyBullet's saved state still lets a
        # grasp depend on the episodes simulated before it in the process (measured: a resumed
        # build's pick-and-place episode differed), and an episode must be a function of its plan.
        if plan.task in self.envs:
            self.envs.pop(plan.task).close()
        return super().make(plan)

    def expert(self, env: TaskEnv) -> Actor:
        return Actor(env.expert())

    def failure_modes(self, plan: Plan) -> list[str]:
        first = planned_mode(self.opts, plan)
        return [first] + [m for m in modes_for(plan.task) if m != first]

    def degraded(self, env: TaskEnv, seed: int, mode: str):
        return degraded_rollout(env, seed, mode, rng(seed, 1))

    def swapped_task(self, task: str, words) -> str:
        return swap_task(task, self.opts.tasks, words)

    def sentence(self, task: str, words) -> str:
        return paraphrase(task, words, INSTRUCTIONS)

    def heldout_sentence(self, task: str) -> str:
        return HELD_OUT_SENTENCES[task]

    def render(self, env: TaskEnv, states: list, camera: str, key: int, view: int, extra: dict) -> list:
        return [env.render(s, camera) for s in states]


def build_panda(out, episodes: int = 200, tasks=None, camera: str | list[str] = DEFAULT_CAMERA,
                size: int = 224, seed: int = 0, workers: int = 2, frames: int = 16,
                progress: bool = True, heldout_cameras=(), extra_cameras=(), heldout_paraphrases: bool = False) -> Path:
    """Build SP-Panda at `out` (SP-RT-1 layout + card.json) and return `out`.

    Resumable: episodes already written are kept, so rerunning an interrupted build finishes it
    with the same result as an uninterrupted one; a larger `episodes` extends a finished build.
    Validation and test episodes also get `frames` evenly spaced frames and `success_frame`
    (frames 0: none).
    Several cameras: each episode (before and after alike) is seen from one of them.
    heldout_cameras: every test episode is also written, from one of these cameras (never a
    training one), before and after only, to the split `test-camera` (name `<episode>-heldout`,
    field `of_episode`). extra_cameras: every training episode is also written seen from each of
    these cameras, as one more training episode each (name `<episode>-<camera>`).
    heldout_paraphrases: every test episode is also written, the same images and label, with its
    instruction task's held-out sentence (no other split uses it) to the split `test-paraphrase`.
    """
    cameras, heldout, extra = check_cameras(camera, heldout_cameras, CAMERAS, "SP-Panda", extra_cameras)
    opts = BuildOptions(seed=check_int("seed", seed, 0), tasks=check_tasks(tasks, DEFAULT_TASKS, TASKS, "panda-gym"), cameras=cameras,
                    size=check_int("size", size, 16, 4096), frames=check_frames(frames),
                    heldout_cameras=heldout, extra_cameras=extra, heldout_paraphrases=bool(heldout_paraphrases))
    check_int("episodes", episodes, 0, MAX_EPISODES)
    check_int("workers", workers, 1)
    require_simulator()  # before the output folder is made or any worker started
    out = Path(out)
    build_options = {**opts.record(RECIPE_VERSION), "heldout_cameras": list(heldout)}
    previous = previous_build(out) or {}
    card = {"name": "SP-Panda", "source": "panda-gym",
            "build": {"episodes": max(episodes, previous.get("episodes", 0)), **build_options}}

    options = continuing(build_options, previous, ("heldout_paraphrases",))  # held-out sentences may be added later
    with resumable_build(out, card, "holds episodes of another build (different recipe, seed, tasks, camera, size, "
                         "frames, held-out or extra cameras, held-out sentences); use another --out folder or the original options",
                         key=options) as writer:
        write_episodes(writer, _plan(opts, episodes), opts.tasks, _EpisodeMaker, opts, quiet_simulator, workers,
                       progress, "SP-Panda", "panda-gym")
    return out
