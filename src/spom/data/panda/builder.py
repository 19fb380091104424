"""The SP-Panda build: which episodes (the plan, shared with SP-MW: spom.data.build) and how
each is made (panda-gym rollouts with their labels, rendered); spom.data.workers runs them in
parallel.

Each episode is a pure function of (seed, episode index, options): its rollout seed, task, kind
and split are derived from them, and every reset starts from the same saved simulator state,
so parallel workers and resumed builds give the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spom.data.build import MAX_EPISODES, Plan, check_int, plan_episodes, previous_build, resumable_build, rng, rollout_seed
from spom.data.panda.failures import DROP_TASKS, Actor, degraded_rollout, modes_for
from spom.data.panda.instructions import INSTRUCTIONS, paraphrase, swap_task
from spom.data.panda.sim import CAMERAS, TASKS, Rollout, TaskEnv, quiet_simulator, require_simulator
from spom.data.workers import make_episodes
from spom.errors import SpomError

# Tasks whose scripted expert succeeds on >= 15 of 20 seeds (docs/data.md, SP-Panda).
DEFAULT_TASKS = ["reach", "pick-and-place"]
DEFAULT_CAMERA = "front"
RECIPE_VERSION = 1  # bumped when the same options would plan or make different episodes
TRIES_PER_MODE = 4  # seeds a policy failure mode gets before the next mode is tried
SUCCESS_TRIES = 10  # seeds the expert gets to succeed
HELDOUT_SPLIT = "test-camera"
_UNIT = 8  # episodes of one task sent to a worker at a time (fewer envs per worker)


@dataclass(frozen=True)
class _Options:
    seed: int
    tasks: tuple
    cameras: tuple  # each episode is seen from one of them (balanced, seeded)
    size: int
    frames: int
    heldout_cameras: tuple = ()  # each test episode also seen from one of them: split test-camera


def _names(plan: Plan, opts: _Options) -> list[str]:
    """The episodes a plan writes: itself, and its held-out-camera copy (test only)."""
    return [plan.name] + ([f"{plan.name}-heldout"] if plan.split == "test" and opts.heldout_cameras else [])


def _plan(opts: _Options, episodes: int) -> list[Plan]:
    return plan_episodes(opts.seed, episodes, opts.tasks, opts.cameras)


def planned_mode(opts: _Options, plan: Plan) -> str:
    """The failure mode a plan's kind stands for: on the tasks that carry a cube, half the
    wrong_target plans (seeded per episode) drop it instead."""
    if plan.kind == "wrong_target" and plan.task in DROP_TASKS and rng(opts.seed, 8, plan.index).random() < 0.5:
        return "dropped_object"
    return plan.kind


class _EpisodeMaker:
    """Runs and renders planned episodes; keeps one env per task."""

    def __init__(self, opts: _Options):
        self.opts = opts
        self.envs: dict[str, TaskEnv] = {}

    def env(self, task: str) -> TaskEnv:
        if task not in self.envs:
            self.envs[task] = TaskEnv(task, self.opts.size)
        return self.envs[task]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()

    def _success(self, plan: Plan) -> tuple[int, Rollout]:
        env = self.env(plan.task)
        for attempt in range(SUCCESS_TRIES):
            seed = rollout_seed(self.opts.seed, plan.index, attempt)
            run = env.rollout(seed, Actor(env.expert()))
            if run.succeeded:
                return seed, run
        raise SpomError(f"task {plan.task}: the scripted expert did not succeed in "
                        f"{SUCCESS_TRIES} tries (episode {plan.index}); choose other --tasks")

    def _failure(self, plan: Plan) -> tuple[int, str, Rollout]:
        """A rollout panda-gym says failed: the planned mode first, then the others."""
        env = self.env(plan.task)
        first = planned_mode(self.opts, plan)
        modes = [first] + [m for m in modes_for(plan.task) if m != first]
        attempt = 0
        for mode in modes:
            for _ in range(TRIES_PER_MODE):
                seed = rollout_seed(self.opts.seed, plan.index, attempt)
                attempt += 1
                run = degraded_rollout(env, seed, mode, rng(seed, 1))
                if run is not None and not run.succeeded:
                    return seed, mode, run
        raise SpomError(f"task {plan.task}: no failed rollout in {attempt} tries "
                        f"(episode {plan.index}); choose other --tasks")

    def make(self, plan: Plan) -> list[dict]:
        if plan.kind in ("early_stop", "noisy_policy", "wrong_target"):
            seed, mode, run = self._failure(plan)
        else:
            seed, run = self._success(plan)
            mode = None if plan.kind == "success" else plan.kind
        words = rng(seed, 2)  # the instruction's draws
        swapped = mode == "instruction_swap"
        said = swap_task(plan.task, self.opts.tasks, words) if swapped else plan.task
        env = self.env(plan.task)
        extra = {"task": plan.task, "source": "panda-gym", "seed": seed, "failure_mode": mode,
                 "camera": plan.camera, "steps": run.steps, "instruction_task": said}
        # Only the frames kept are rendered: first and last, and K evenly spaced for validation
        # and test.
        video = plan.split in ("valid", "test")
        picks = np.linspace(0, run.steps, self.opts.frames if video else 2).round().astype(int)
        images = [env.render(run.states[i], plan.camera) for i in picks]
        if video:
            # the first frame at which the instruction is fulfilled; a swapped one never is
            hits = [k for k, i in enumerate(picks) if run.success_at(i)]
            extra["success_frame"] = hits[0] if hits and not swapped else None
        episode = {"name": plan.name, "split": plan.split, "instruction": paraphrase(said, words),
                   "label": mode is None, "extra": extra, "before": images[0], "after": images[-1],
                   "frames": images if video else []}
        if len(_names(plan, self.opts)) == 1:
            return [episode]
        # The same rollout from a camera training never saw: a paired measure of viewpoint
        # shift, before and after only.
        cams = self.opts.heldout_cameras
        camera = cams[int(rng(self.opts.seed, 7, plan.index).integers(len(cams)))]
        other = {**extra, "camera": camera, "of_episode": plan.name}
        other.pop("success_frame", None)
        before, after = (env.render(run.states[i], camera) for i in (0, -1))
        return [episode, {**episode, "name": _names(plan, self.opts)[1], "split": HELDOUT_SPLIT, "extra": other,
                          "before": before, "after": after, "frames": []}]


def _check_tasks(tasks) -> tuple:
    if tasks is None:
        return tuple(DEFAULT_TASKS)
    if isinstance(tasks, str):
        tasks = tasks.replace(",", " ").split()
    names = []
    for t in tasks:
        if t not in TASKS:
            raise SpomError(f"unknown or unsupported panda-gym task {t!r} (supported: {', '.join(TASKS)})")
        if t not in names:
            names.append(t)
    if not names:
        raise SpomError("no panda-gym tasks given")
    return tuple(names)


def _check_cameras(camera, heldout_cameras) -> tuple[tuple, tuple]:
    cameras = (camera,) if isinstance(camera, str) else tuple(dict.fromkeys(camera))
    for c in cameras or ("",):
        if c not in CAMERAS:
            raise SpomError(f"unknown SP-Panda camera {c!r} (known: {', '.join(CAMERAS)})")
    heldout = (heldout_cameras,) if isinstance(heldout_cameras, str) else tuple(dict.fromkeys(heldout_cameras))
    for c in heldout:
        if c not in CAMERAS:
            raise SpomError(f"unknown SP-Panda camera {c!r} in --heldout-cameras (known: {', '.join(CAMERAS)})")
        if c in cameras:
            raise SpomError(f"--heldout-cameras {c}: also a training camera (--camera); a held-out camera is "
                            "one training never sees")
    return cameras, heldout


def build_panda(out, episodes: int = 200, tasks=None, camera: str | list[str] = DEFAULT_CAMERA,
                size: int = 224, seed: int = 0, workers: int = 2, frames: int = 16,
                progress: bool = True, heldout_cameras=()) -> Path:
    """Build SP-Panda at `out` (SP-RT-1 layout + card.json) and return `out`.

    Resumable: episodes already written are kept, so rerunning an interrupted build finishes it
    with the same result as an uninterrupted one; a larger `episodes` extends a finished build.
    Validation and test episodes also get `frames` evenly spaced frames and `success_frame`.
    Several cameras: each episode (before and after alike) is seen from one of them.
    heldout_cameras: every test episode is also written, from one of these cameras (never a
    training one), before and after only, to the split `test-camera` (name `<episode>-heldout`,
    field `of_episode`).
    """
    cameras, heldout = _check_cameras(camera, heldout_cameras)
    opts = _Options(seed=check_int("seed", seed, 0), tasks=_check_tasks(tasks), cameras=cameras,
                    size=check_int("size", size, 16, 4096), frames=check_int("frames", frames, 2, 1000),
                    heldout_cameras=heldout)
    check_int("episodes", episodes, 0, MAX_EPISODES)
    check_int("workers", workers, 1)
    require_simulator()  # before the output folder is made or any worker started
    out = Path(out)
    build_options = {"recipe": RECIPE_VERSION, "tasks": list(opts.tasks),
                     "camera": cameras[0] if len(cameras) == 1 else list(cameras),
                     "size": opts.size, "seed": opts.seed, "frames": opts.frames,
                     "heldout_cameras": list(heldout)}
    previous = previous_build(out) or {}
    card = {"name": "SP-Panda", "source": "panda-gym",
            "build": {"episodes": max(episodes, previous.get("episodes", 0)), **build_options}}

    def options(build: dict | None) -> dict:
        """What must match to continue a build: a larger `episodes` extends it."""
        return {k: (build or {}).get(k) for k in build_options}

    with resumable_build(out, card, "holds episodes of another build (different recipe, seed, tasks, camera, size, "
                         "frames or held-out cameras); use another --out folder or the original options",
                         key=options) as writer:
        todo = [p for p in _plan(opts, episodes) if not all(writer.has(n) for n in _names(p, opts))]
        # Episodes of one task travel together, so each worker builds fewer task envs.
        by_task = [[p for p in todo if p.task == t] for t in opts.tasks]
        units = [ps[i:i + _UNIT] for ps in by_task for i in range(0, len(ps), _UNIT)]
        bar = tqdm(total=episodes, initial=episodes - len(todo), desc="SP-Panda", unit="episode",
                   disable=None if progress else True)

        def save(results):
            for r in results:
                if not writer.has(r["name"]):  # a kill may have left an episode without its held-out copy
                    writer.write(r["name"], r["split"], r["instruction"], r["before"], r["after"],
                                 r["label"], r["extra"], r["frames"])
                if r["split"] != HELDOUT_SPLIT:
                    bar.update()

        with bar:
            make_episodes(units, partial(_EpisodeMaker, opts), quiet_simulator, workers, save, "panda-gym")
    return out
