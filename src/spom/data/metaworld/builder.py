"""The SP-MW build: which episodes (the plan) and how each is made (rollouts with their labels,
rendered); spom.data.workers runs them in parallel.

Each episode is a pure function of (seed, episode index, options): its rollout seed, task, kind
and split are derived from them, so parallel workers and resumed builds give the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spom.data.build import (MAX_EPISODES, TASK_SPLIT, Plan, check_int, heldout_task_episodes, plan_episodes,
                             previous_build, resumable_build, rng, rollout_seed)
from spom.data.instructions import INSTRUCTIONS, paraphrase, swap_task
from spom.data.metaworld.failures import POLICY_FAILURES, Actor, degraded_rollout
from spom.data.metaworld.scene import LEVELS, camera_effects, draw_scene
from spom.data.metaworld.sim import CAMERAS, Rollout, TaskEnv, quiet_simulator, require_simulator
from spom.data.workers import make_episodes
from spom.errors import SpomError

# Experts that succeed reliably (≥ 18/20 seeds, success flag stable once reached; checked with
# metaworld 3.1.1), including the antonym pairs sharing a scene. handle-press is left out: its
# success flag is only transiently true under its expert.
DEFAULT_TASKS = [
    "drawer-open", "drawer-close", "door-open", "door-close", "window-open", "window-close",
    "faucet-open", "faucet-close", "door-lock", "door-unlock", "coffee-push", "coffee-pull",
    "plate-slide", "plate-slide-back", "button-press-topdown", "coffee-button", "dial-turn",
    "hammer", "pick-place", "push", "shelf-place", "bin-picking", "assembly", "stick-push",
    "peg-unplug-side", "handle-pull-side", "basketball",
]
# Reliable tasks kept out of the default build, for zero-shot evaluation on unseen tasks (split
# test-task): an antonym pair and three single tasks (experts ≥ 15/20 with metaworld 3.1.1).
DEFAULT_HELDOUT_TASKS = ["plate-slide-side", "plate-slide-back-side", "button-press", "sweep", "pick-out-of-hole"]

RECIPE_VERSION = 2  # bumped when the same options would plan different episodes (2: stratified splits)
TRIES_PER_MODE = 4  # seeds a policy failure mode gets before the next mode is tried
SUCCESS_TRIES = 10  # seeds the expert gets to succeed
_UNIT = 8  # episodes of one task sent to a worker at a time (fewer envs per worker)


@dataclass(frozen=True)
class _Options:
    seed: int
    tasks: tuple
    cameras: tuple  # each episode is seen from one of them (balanced, seeded)
    size: int
    frames: int
    randomize: str = "none"  # scene.LEVELS
    heldout_cameras: tuple = ()  # each test episode also seen from one of them: split test-camera
    heldout_tasks: tuple = ()  # tasks training never sees, episodes of them in split test-task


HELDOUT_SPLIT = "test-camera"


def _names(plan: Plan, opts: _Options) -> list[str]:
    """The episodes a plan writes: itself, and its held-out-camera copy (test only)."""
    return [plan.name] + ([f"{plan.name}-heldout"] if plan.split == "test" and opts.heldout_cameras else [])


def _plan(opts: _Options, episodes: int) -> list[Plan]:
    """The build's episodes, then those of its held-out tasks."""
    return plan_episodes(opts.seed, episodes, opts.tasks, opts.cameras) + \
        (plan_episodes(opts.seed, heldout_task_episodes(episodes), opts.heldout_tasks, opts.cameras, series=1)
         if opts.heldout_tasks else [])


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
            seed = rollout_seed(self.opts.seed, plan.key, attempt)
            run = env.rollout(seed, Actor(env.policy))
            if run.succeeded:
                return seed, run
        raise SpomError(f"task {plan.task}: the scripted expert did not succeed in "
                        f"{SUCCESS_TRIES} tries ({plan.name}); choose other --tasks")

    def _failure(self, plan: Plan) -> tuple[int, str, Rollout]:
        """A rollout Meta-World says failed: the planned mode first, then the others."""
        env = self.env(plan.task)
        modes = [plan.kind] + [m for m in POLICY_FAILURES if m != plan.kind]
        attempt = 0
        for mode in modes:
            for _ in range(TRIES_PER_MODE):
                seed = rollout_seed(self.opts.seed, plan.key, attempt)
                attempt += 1
                run = degraded_rollout(env, seed, mode, rng(seed, 1))
                if run is not None and not run.succeeded:
                    return seed, mode, run
        raise SpomError(f"task {plan.task}: no failed rollout in {attempt} tries "
                        f"({plan.name}); choose other --tasks")

    def make(self, plan: Plan) -> list[dict]:
        if plan.kind in POLICY_FAILURES:
            seed, mode, run = self._failure(plan)
        else:
            seed, run = self._success(plan)
            mode = None if plan.kind == "success" else plan.kind
        words = rng(seed, 2)  # the instruction's draws
        swapped = mode == "instruction_swap"
        said = swap_task(plan.task, self.opts.tasks + self.opts.heldout_tasks, words) if swapped else plan.task
        env = self.env(plan.task)
        extra = {"task": plan.task, "source": "metaworld", "seed": seed, "failure_mode": mode,
                 "camera": plan.camera, "steps": run.steps, "instruction_task": said}
        # Only the frames kept are rendered: first and last, and K evenly spaced for validation
        # (where a stream's alarm rule is chosen) and test (where it is measured).
        video = plan.split in ("valid", "test")
        picks = np.linspace(0, run.steps, self.opts.frames if video else 2).round().astype(int)
        images = self._seen(env, [run.states[i] for i in picks], plan.camera, plan.key, 0, extra)
        if video:
            # the first frame at which the instruction is fulfilled; a swapped one never is
            hits = [k for k, i in enumerate(picks) if run.success_at(i)]
            extra["success_frame"] = hits[0] if hits and not swapped else None
        episode = {"name": plan.name, "split": plan.split, "instruction": paraphrase(said, words),
                   "label": mode is None, "extra": extra, "before": images[0], "after": images[-1],
                   "frames": images if video else []}
        if len(_names(plan, self.opts)) == 1:
            return [episode]
        # The same rollout from a camera training never saw (and its own pose and light draws):
        # a paired measure of viewpoint shift, before and after only.
        cams = self.opts.heldout_cameras
        camera = cams[int(rng(self.opts.seed, 7, plan.key).integers(len(cams)))]
        other = {**extra, "camera": camera, "of_episode": plan.name}
        other.pop("success_frame", None)
        before, after = self._seen(env, [run.states[0], run.states[-1]], camera, plan.key, 1, other)
        return [episode, {**episode, "name": _names(plan, self.opts)[1], "split": HELDOUT_SPLIT, "extra": other,
                          "before": before, "after": after, "frames": []}]

    def _seen(self, env: TaskEnv, states: list, camera: str, key: int, view: int, extra: dict) -> list:
        """The states rendered from `camera` under the episode's scene draws (view 0: its own
        camera, 1: the held-out one), recorded in extra["scene"] when randomised."""
        level = self.opts.randomize
        scene = draw_scene(level, rng(self.opts.seed, 5, key, view))
        noise = rng(self.opts.seed, 6, key, view)
        if level != "none":
            extra["scene"] = scene.to_dict()
        return [camera_effects(env.render(s, camera, scene), scene, noise) for s in states]


def _check_tasks(tasks, option: str = "--tasks") -> tuple:
    if tasks is None:
        return tuple(DEFAULT_TASKS)
    if isinstance(tasks, str):
        tasks = tasks.replace(",", " ").split()
    names = []
    for t in tasks:
        name = t[:-3] if t.endswith("-v3") else t
        if name not in INSTRUCTIONS:
            raise SpomError(f"unknown or unsupported Meta-World task {t!r} in {option} "
                            f"(supported: {', '.join(sorted(INSTRUCTIONS))})")
        if name not in names:
            names.append(name)
    if not names and option == "--tasks":
        raise SpomError("no Meta-World tasks given")
    return tuple(names)


def build_metaworld(out, episodes: int = 200, tasks=None, camera: str | list[str] = "corner",
                    size: int = 224, seed: int = 0, workers: int = 2, frames: int = 16,
                    progress: bool = True, randomize: str = "none", heldout_cameras=(), heldout_tasks=()) -> Path:
    """Build SP-MW at `out` (SP-RT-1 layout + card.json) and return `out`.

    Resumable: episodes already written are kept, so rerunning an interrupted build finishes it
    with the same result as an uninterrupted one; a larger `episodes` extends a finished build.
    Validation and test episodes also get `frames` evenly spaced frames and `success_frame`.
    Several cameras: each episode (before and after alike) is seen from one of them.
    randomize (none, light, full): per-episode camera pose, light and camera-effect draws
    (scene.py), recorded in each info.json entry as `scene`. heldout_cameras: every test
    episode is also written, from one of these cameras (never a training one), before and after
    only, to the split `test-camera` (name `<episode>-heldout`, field `of_episode`).
    heldout_tasks: tasks training never sees; the build adds episodes of them (3 per 20 build
    episodes, the same mix) to the split `test-task` (names `task-episode<N>`).
    """
    cameras = (camera,) if isinstance(camera, str) else tuple(dict.fromkeys(camera))
    for c in cameras or ("",):
        if c not in CAMERAS:
            raise SpomError(f"unknown Meta-World camera {c!r} (known: {', '.join(CAMERAS)})")
    heldout = (heldout_cameras,) if isinstance(heldout_cameras, str) else tuple(dict.fromkeys(heldout_cameras))
    for c in heldout:
        if c not in CAMERAS:
            raise SpomError(f"unknown Meta-World camera {c!r} in --heldout-cameras (known: {', '.join(CAMERAS)})")
        if c in cameras:
            raise SpomError(f"--heldout-cameras {c}: also a training camera (--camera); a held-out camera is "
                            "one training never sees")
    unseen = _check_tasks(heldout_tasks, "--heldout-tasks")
    if randomize not in LEVELS:
        raise SpomError(f"--randomize must be one of {', '.join(LEVELS)} (got {randomize!r})")
    opts = _Options(seed=check_int("seed", seed, 0), tasks=_check_tasks(tasks), cameras=cameras,
                    size=check_int("size", size, 16, 4096),
                    frames=check_int("frames", frames, 2, 1000), randomize=randomize, heldout_cameras=heldout,
                    heldout_tasks=unseen)
    for t in set(opts.tasks) & set(unseen):
        raise SpomError(f"--heldout-tasks {t}: also a training task (--tasks); a held-out task is one training "
                        "never sees")
    check_int("episodes", episodes, 0, MAX_EPISODES)
    check_int("workers", workers, 1)
    require_simulator()  # before the output folder is made or any worker started
    out = Path(out)
    build_options = {"recipe": RECIPE_VERSION, "tasks": list(opts.tasks),
                     "camera": cameras[0] if len(cameras) == 1 else list(cameras),
                     "size": opts.size, "seed": opts.seed, "frames": opts.frames,
                     # recorded where not the default, so builds made before these options still extend
                     **({"randomize": randomize} if randomize != "none" else {}),
                     **({"heldout_cameras": list(heldout)} if heldout else {}),
                     **({"heldout_tasks": list(unseen)} if unseen else {})}
    previous = previous_build(out) or {}
    card = {"name": "SP-MW", "source": "metaworld",
            "build": {"episodes": max(episodes, previous.get("episodes", 0)), **build_options},
            # the tasks training never saw: those of test-task, else the reliable ones left out
            "heldout_tasks": list(unseen) or [t for t in DEFAULT_HELDOUT_TASKS if t not in opts.tasks]}

    def options(build: dict | None) -> dict:
        """What must match to continue a build: a larger `episodes` extends it, and held-out
        cameras or tasks may be added to one made without them (a demo folder from before they
        existed)."""
        keys = [k for k in build_options if k not in ("heldout_cameras", "heldout_tasks") or previous.get(k)]
        return {k: (build or {}).get(k) for k in keys}

    with resumable_build(out, card, "holds episodes of another build (different recipe, seed, tasks, camera, size, "
                         "frames, randomize, held-out cameras or tasks); use another --out folder or the original options",
                         key=options) as writer:
        plans = _plan(opts, episodes)
        todo = [p for p in plans if not all(writer.has(n) for n in _names(p, opts))]
        # Episodes of one task travel together, so each worker builds fewer task envs.
        by_task = [[p for p in todo if p.task == t] for t in opts.tasks + opts.heldout_tasks]
        units = [ps[i:i + _UNIT] for ps in by_task for i in range(0, len(ps), _UNIT)]
        bar = tqdm(total=len(plans), initial=len(plans) - len(todo), desc="SP-MW", unit="episode",
                   disable=None if progress else True)

        def save(results):
            for r in results:
                if not writer.has(r["name"]):  # a kill may have left an episode without its held-out copy
                    writer.write(r["name"], r["split"], r["instruction"], r["before"], r["after"],
                                 r["label"], r["extra"], r["frames"])
                if r["split"] != HELDOUT_SPLIT:
                    bar.update()

        with bar:
            make_episodes(units, partial(_EpisodeMaker, opts), quiet_simulator, workers, save, "Meta-World")
    return out
