"""What the simulator builders (SP-MW, SP-Panda) share: the recorded rollout, the episode maker
(an expert's success or a degraded expert's failure, both as the simulator reports them; the
instruction; the frames kept; the held-out-camera copy) and the build loop. Each platform
supplies its environment, experts, failure modes, sentences and renderer as the maker's hooks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np
from tqdm import tqdm

from spom.data.build import FAILURE_MODES, Plan, rng, rollout_seed
from spom.data.workers import make_episodes
from spom.errors import SpomError

CAMERA_SPLIT = "test-camera"
PARAPHRASE_SPLIT = "test-paraphrase"
ORBIT = "orbit"  # the camera of an orbit view: the platform's render hook draws its pose
SETTLE_STEPS = 10  # steps run after the first reported success before the label is read
SUCCESS_TRIES = 10  # seeds the expert gets to succeed
TRIES_PER_MODE = 4  # seeds a policy failure mode gets before the next mode is tried
_UNIT = 8  # episodes of one task sent to a worker at a time (fewer envs per worker)

# The degraded experts' settings, the same on every platform.
HOLD_STEPS = 20  # an early-stopped arm holds still this long, so objects settle
STOP_FRACTION = (0.2, 0.8)  # early_stop: share of the expert's time to success that is run
NOISE_THETA, NOISE_SIGMA = 0.05, 0.3  # Ornstein-Uhlenbeck noise: ~20-step correlation, std ~1
NOISE_WEIGHT = 0.85  # noisy action = 15% expert + 85% noise (weaker noise is simply corrected)
TARGET_SHIFT = (0.10, 0.20)  # wrong_target: metres the goal (and object) are displaced in x-y


def target_shift(rng: np.random.Generator) -> np.ndarray:
    """wrong_target's x-y displacement: TARGET_SHIFT metres in a random direction."""
    angle = rng.uniform(0, 2 * np.pi)
    return rng.uniform(*TARGET_SHIFT) * np.array([np.cos(angle), np.sin(angle), 0])


def noisy(action: np.ndarray, noise: np.ndarray, rng: np.random.Generator) -> None:
    """noisy_policy: advance the Ornstein-Uhlenbeck `noise` a step and blend it into the action's
    first three (translation) components, both in place."""
    noise += -NOISE_THETA * noise + NOISE_SIGMA * rng.standard_normal(3)
    action[:3] = (1 - NOISE_WEIGHT) * action[:3] + NOISE_WEIGHT * np.clip(noise, -1, 1)


def early_stop_rollout(env, seed: int, rng: np.random.Generator, actor: Callable) -> "Rollout | None":
    """early_stop: the expert (actor(None)) stopped after part of the time it takes to succeed
    on this seed, then held still (actor(stop)); None where it never succeeds."""
    reference = env.rollout(seed, actor(None))
    if reference.first_success is None:
        return None
    stop = max(1, int(rng.uniform(*STOP_FRACTION) * reference.first_success))
    return env.rollout(seed, actor(stop), stop + HOLD_STEPS)


@dataclass(frozen=True)
class BuildOptions:
    """What every simulator build is a function of (a platform's own options extend it)."""

    seed: int
    tasks: tuple
    cameras: tuple  # each episode is seen from one of them (balanced, seeded)
    size: int
    frames: int
    heldout_cameras: tuple = ()  # each test episode also seen from one of them: split test-camera
    extra_cameras: tuple = ()  # each training episode also seen from each of them, as more training episodes
    orbit_views: int = 0  # and from this many cameras drawn around the table (camera ORBIT; SP-MW only)
    heldout_paraphrases: bool = False  # each test episode also asked in a sentence training never read: split test-paraphrase

    def record(self, recipe: int) -> dict:
        """The options every simulator build records in card.json (a platform adds its own)."""
        return {"recipe": recipe, "tasks": list(self.tasks),
                "camera": self.cameras[0] if len(self.cameras) == 1 else list(self.cameras),
                "size": self.size, "seed": self.seed, "frames": self.frames,
                # recorded where given, so builds made before the option still extend
                **({"extra_cameras": list(self.extra_cameras)} if self.extra_cameras else {}),
                **({"orbit_views": self.orbit_views} if self.orbit_views else {}),
                **({"heldout_paraphrases": True} if self.heldout_paraphrases else {})}


@dataclass
class Rollout:
    states: list  # simulator state before the first step and after every step
    success: list  # the simulator's success flag after every step
    observations: list = field(default_factory=list)  # where a platform keeps them, same indexing as states

    @property
    def steps(self) -> int:
        return len(self.success)

    @property
    def succeeded(self) -> bool:
        return bool(self.success and self.success[-1])

    @property
    def first_success(self) -> int | None:
        return next((t for t, s in enumerate(self.success) if s), None)

    def success_at(self, state_index: int) -> bool:
        return state_index > 0 and self.success[state_index - 1]


def episode_names(plan: Plan, opts: BuildOptions) -> list[str]:
    """The episodes a plan writes: itself, its held-out-camera and held-out-sentence copies (test
    only) and its copies from the extra cameras and orbit views (train only)."""
    heldout = [f"{plan.name}-heldout"] if plan.split == "test" and opts.heldout_cameras else []
    heldout += [f"{plan.name}-paraphrase"] if plan.split == "test" and opts.heldout_paraphrases else []
    extra = [f"{plan.name}-{c}" for c in opts.extra_cameras] + [f"{plan.name}-{ORBIT}{i}" for i in range(opts.orbit_views)]
    return [plan.name] + heldout + (extra if plan.split == "train" else [])


def _camera_list(cameras) -> tuple:
    return (cameras,) if isinstance(cameras, str) else tuple(dict.fromkeys(cameras))


def check_cameras(camera, heldout_cameras, known, platform: str, extra_cameras=()) -> tuple[tuple, tuple, tuple]:
    """(training cameras, held-out cameras, extra cameras), each known and none in two of them;
    else SpomError."""
    cameras, heldout, extra = _camera_list(camera), _camera_list(heldout_cameras), _camera_list(extra_cameras)
    for option, given in (("--camera", cameras or ("",)), ("--heldout-cameras", heldout), ("--extra-cameras", extra)):
        for c in given:
            if c not in known:
                raise SpomError(f"unknown {platform} camera {c!r} in {option} (known: {', '.join(known)})")
    for c in heldout:
        if c in cameras or c in extra:
            raise SpomError(f"--heldout-cameras {c}: also a training camera (--camera or --extra-cameras); a "
                            "held-out camera is one training never sees")
    for c in extra:
        if c in cameras:
            raise SpomError(f"--extra-cameras {c}: already a --camera; an extra camera adds a view the "
                            "episodes do not have")
    return cameras, heldout, extra


def check_tasks(tasks, default, known, platform: str, option: str = "--tasks", name=lambda t: t) -> tuple:
    """The tasks asked for (None: `default`; a string: comma- or space-separated), each
    name(t) in `known`, without repeats; an unknown one is a SpomError naming it and the option."""
    if tasks is None:
        return tuple(default)
    if isinstance(tasks, str):
        tasks = tasks.replace(",", " ").split()
    names = []
    for t in tasks:
        n = name(t)
        if n not in known:
            raise SpomError(f"unknown or unsupported {platform} task {t!r} in {option} "
                            f"(supported: {', '.join(sorted(known))})")
        if n not in names:
            names.append(n)
    if not names and option == "--tasks":
        raise SpomError(f"no {platform} tasks given")
    return tuple(names)


class EpisodeMaker:
    """Runs and renders planned episodes; keeps one env per task. `opts` has at least seed,
    tasks, frames and heldout_cameras; subclasses give the platform's hooks below."""

    source = ""  # the platform, recorded in every episode as `source`

    def __init__(self, opts):
        self.opts = opts
        self.envs: dict = {}

    # -- the platform's hooks
    def new_env(self, task: str):
        raise NotImplementedError

    def expert(self, env):
        """The scripted expert's actor for one rollout."""
        raise NotImplementedError

    def failure_modes(self, plan: Plan) -> list[str]:
        """The policy failure modes to try for a failure plan, the planned one first."""
        raise NotImplementedError

    def degraded(self, env, seed: int, mode: str) -> Rollout | None:
        """The rollout of `seed` under a failure mode (None: nothing to degrade on this seed)."""
        raise NotImplementedError

    def swapped_task(self, task: str, words: np.random.Generator) -> str:
        raise NotImplementedError

    def sentence(self, task: str, words: np.random.Generator) -> str:
        raise NotImplementedError

    def heldout_sentence(self, task: str) -> str:
        """The task's sentence that train, valid and test never use (split test-paraphrase)."""
        raise NotImplementedError

    def render(self, env, states: list, camera: str, key: int, view: int, extra: dict) -> list:
        """The states seen from `camera` (view 0: the episode's own, 1: its held-out copy, 2 on:
        extra cameras, 100 on: orbit views, whose camera is ORBIT); may record what it drew in
        `extra`."""
        raise NotImplementedError

    # -- shared
    def env(self, task: str):
        if task not in self.envs:
            self.envs[task] = self.new_env(task)
        return self.envs[task]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()

    def _success(self, plan: Plan) -> tuple[int, Rollout]:
        env = self.env(plan.task)
        for attempt in range(SUCCESS_TRIES):
            seed = rollout_seed(self.opts.seed, plan.key, attempt)
            run = env.rollout(seed, self.expert(env))
            if run.succeeded:
                return seed, run
        raise SpomError(f"task {plan.task}: the scripted expert did not succeed in "
                        f"{SUCCESS_TRIES} tries ({plan.name}); choose other --tasks")

    def _failure(self, plan: Plan) -> tuple[int, str, Rollout]:
        """A rollout the simulator says failed: the planned mode first, then the others."""
        env = self.env(plan.task)
        attempt = 0
        for mode in self.failure_modes(plan):
            for _ in range(TRIES_PER_MODE):
                seed = rollout_seed(self.opts.seed, plan.key, attempt)
                attempt += 1
                run = self.degraded(env, seed, mode)
                if run is not None and not run.succeeded:
                    return seed, mode, run
        raise SpomError(f"task {plan.task}: no failed rollout in {attempt} tries "
                        f"({plan.name}); choose other --tasks")

    def make(self, plan: Plan) -> list[dict]:
        if plan.kind in FAILURE_MODES[1:]:  # a policy failure: the rollout itself fails
            seed, mode, run = self._failure(plan)
        else:
            seed, run = self._success(plan)
            mode = None if plan.kind == "success" else plan.kind
        words = rng(seed, 2)  # the instruction's draws
        swapped = mode == "instruction_swap"
        said = self.swapped_task(plan.task, words) if swapped else plan.task
        env = self.env(plan.task)
        extra = {"task": plan.task, "source": self.source, "seed": seed, "failure_mode": mode,
                 "camera": plan.camera, "steps": run.steps, "instruction_task": said}
        # Only the frames kept are rendered: first and last, and K evenly spaced for validation
        # (where a stream's alarm rule is chosen) and test (where it is measured), if K > 0.
        video = plan.split in ("valid", "test") and self.opts.frames > 0
        picks = np.linspace(0, run.steps, self.opts.frames if video else 2).round().astype(int)
        images = self.render(env, [run.states[i] for i in picks], plan.camera, plan.key, 0, extra)
        if video:
            # the first frame at which the instruction is fulfilled; a swapped one never is
            hits = [k for k, i in enumerate(picks) if run.success_at(i)]
            extra["success_frame"] = hits[0] if hits and not swapped else None
        episode = {"name": plan.name, "split": plan.split, "instruction": self.sentence(said, words),
                   "label": mode is None, "extra": extra, "before": images[0], "after": images[-1],
                   "frames": images if video else []}
        episodes = [episode]

        def copy(name: str, split: str, camera: str, view: int) -> dict:
            """The same rollout seen from `camera` under its own scene draws, before and after only."""
            other = {**extra, "camera": camera, "of_episode": plan.name}
            other.pop("success_frame", None)
            before, after = self.render(env, [run.states[0], run.states[-1]], camera, plan.key, view, other)
            return {**episode, "name": name, "split": split, "extra": other, "before": before, "after": after,
                    "frames": []}

        if plan.split == "test" and self.opts.heldout_cameras:
            # from a camera training never saw: a paired measure of viewpoint shift
            cams = self.opts.heldout_cameras
            camera = cams[int(rng(self.opts.seed, 7, plan.key).integers(len(cams)))]
            episodes.append(copy(f"{plan.name}-heldout", CAMERA_SPLIT, camera, 1))
        if plan.split == "test" and self.opts.heldout_paraphrases:
            # the same images and label, in words training never read: a paired measure of phrasing
            other = {**extra, "of_episode": plan.name, "sentence": "held_out"}
            other.pop("success_frame", None)
            episodes.append({**episode, "name": f"{plan.name}-paraphrase", "split": PARAPHRASE_SPLIT,
                             "instruction": self.heldout_sentence(said), "extra": other, "frames": []})
        if plan.split == "train":  # more viewpoints for training without more simulation
            episodes += [copy(f"{plan.name}-{c}", "train", c, 2 + i) for i, c in enumerate(self.opts.extra_cameras)]
            # views 100 on: adding extra cameras to a build leaves its orbit views as they were
            episodes += [copy(f"{plan.name}-{ORBIT}{i}", "train", ORBIT, 100 + i) for i in range(self.opts.orbit_views)]
        assert [e["name"] for e in episodes] == episode_names(plan, self.opts)
        return episodes


def write_episodes(writer, plans: list[Plan], tasks, maker: type[EpisodeMaker], opts, quiet: Callable[[], None],
                   workers: int, progress: bool, desc: str, simulator: str) -> None:
    """Make (with maker(opts)) and write every planned episode `writer` lacks, held-out copies
    included, in `workers` processes; episodes of one task travel together, so each worker
    builds fewer task envs."""
    todo = [p for p in plans if not all(writer.has(n) for n in episode_names(p, opts))]
    by_task = [[p for p in todo if p.task == t] for t in tasks]
    units = [ps[i:i + _UNIT] for ps in by_task for i in range(0, len(ps), _UNIT)]
    bar = tqdm(total=len(plans), initial=len(plans) - len(todo), desc=desc, unit="episode",
               disable=None if progress else True)

    def save(results):
        for r in results:
            if not writer.has(r["name"]):  # a kill may have left an episode without its copies
                writer.write(r["name"], r["split"], r["instruction"], r["before"], r["after"],
                             r["label"], r["extra"], r["frames"])
            if "of_episode" not in r["extra"]:  # a planned episode, not a copy
                bar.update()

    with bar:
        make_episodes(units, partial(maker, opts), quiet, workers, save, simulator)
