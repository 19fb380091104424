"""SP-MW: a success-prediction dataset of real Meta-World v3 rollouts, in the SP-RT-1 layout.

Every episode is one scripted-expert rollout of one task, rendered before and after. Labels are
Meta-World's own `info["success"]` at the last step, never our geometry:
- success: the expert runs until Meta-World reports success, then a few more steps; kept only
  if success still holds at the end;
- policy failures, kept only if Meta-World reports failure at the end: `early_stop` (the expert
  stops part of the way), `noisy_policy` (strong temporally correlated action noise),
  `wrong_target` (the expert sees the object and goal displaced);
- `instruction_swap`: a successful rollout given another task's instruction (preferably the
  antonym sharing the scene), as in SP-RT-1; label False.

Each episode is a pure function of (seed, episode index, options): its rollout seed, task, kind
and split are derived from them, so parallel workers and resumed builds give the same bytes.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spom.data.card import CARD_NAME, write_card
from spom.data.instructions import INSTRUCTIONS, paraphrase, swap_task
from spom.data.layout import DatasetWriter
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
# Reliable tasks kept out of the default build, for zero-shot evaluation on unseen tasks.
DEFAULT_HELDOUT_TASKS = ["button-press", "sweep", "pick-out-of-hole"]
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
POLICY_FAILURES = ("early_stop", "noisy_policy", "wrong_target")
FAILURE_MODES = ("instruction_swap", *POLICY_FAILURES)

# The mix, as a block of 30 episodes shuffled per block: 1/3 negatives, 40% of them swaps.
_KIND_BLOCK = (["success"] * 20 + ["instruction_swap"] * 4
               + ["early_stop"] * 2 + ["noisy_policy"] * 2 + ["wrong_target"] * 2)
_SPLIT_BLOCK = ["train"] * 14 + ["valid"] * 3 + ["test"] * 3  # 70/15/15 per 20 episodes

RECIPE_VERSION = 2  # bumped when the same options would plan different episodes (2: stratified splits)
SETTLE_STEPS = 10  # steps run after the first reported success before the label is read
HOLD_STEPS = 20  # an early-stopped arm holds still this long, so objects settle
STOP_FRACTION = (0.2, 0.8)  # early_stop: share of the expert's time to success that is run
NOISE_THETA, NOISE_SIGMA = 0.05, 0.3  # Ornstein-Uhlenbeck noise: ~20-step correlation, std ~1
NOISE_WEIGHT = 0.85  # noisy action = 15% expert + 85% noise (weaker noise is simply corrected)
TARGET_SHIFT = (0.10, 0.20)  # wrong_target: metres the object and goal are displaced in x-y
TRIES_PER_MODE = 4
SUCCESS_TRIES = 10
_MAX_EPISODES = 1_000_000
_MAX_ATTEMPTS = 100
_UNIT = 8  # episodes of one task sent to a worker at a time (fewer envs per worker)


def rollout_seed(seed: int, index: int, attempt: int) -> int:
    """The simulator seed of an episode's attempt: distinct for every (index, attempt) of a
    build, so no two episodes (in any splits) share a scene."""
    return (seed * _MAX_EPISODES + index) * _MAX_ATTEMPTS + attempt


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(list(key))


def _quiet_simulator() -> None:
    """Offscreen rendering without a display, and no gymnasium/metaworld warning noise."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    warnings.simplefilter("ignore")


@dataclass
class Rollout:
    states: list  # MuJoCo integration state before the first step and after every step
    success: list  # info["success"] after every step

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


class TaskEnv:
    """One Meta-World v3 task: seeded resets, scripted rollouts, frames rendered on demand."""

    def __init__(self, task: str, size: int = 224, fast: bool = True):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* environments)
        from metaworld.policies import ENV_POLICY_MAP

        # num_goals=1: MT1's pre-drawn goals are unused (every reset draws its own from the seed).
        self.env = gym.make("Meta-World/MT1", env_name=f"{task}-v3", num_goals=1,
                            render_mode="rgb_array", camera_name="corner", width=size, height=size)
        self.env.reset(seed=0)  # sets an MT1 task: goal observable, as the experts need
        self.raw = raw = self.env.unwrapped
        # Draw each reset's object and goal positions from raw.np_random (seeded per episode)
        # instead of replaying the frozen MT1 goal.
        raw._freeze_rand_vec = False
        raw.seeded_rand_vec = True
        self.policy = ENV_POLICY_MAP[f"{task}-v3"]()
        self.horizon = raw.max_path_length
        self.viewer = self._open_viewer(size, fast)

    def _open_viewer(self, size: int, fast: bool):
        """fast: ~8x cheaper frames on CPU (software OpenGL). Most of a default frame goes to
        the 4096² shadow map and 4x multisampling; reflections cost a little more."""
        import mujoco

        vis = self.raw.model.vis
        if fast:  # read when the GL context is made, i.e. at the first render
            vis.quality.shadowsize = 0
            vis.quality.offsamples = 0
            vis.global_.offwidth = vis.global_.offheight = size
        self.raw.render()
        viewer = self.raw.mujoco_renderer.viewer
        if fast:
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return viewer

    def rollout(self, seed: int, actor: Actor, steps: int | None = None) -> Rollout:
        import mujoco

        raw = self.raw
        raw.seed(seed)
        obs, _ = raw.reset()
        kind = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(raw.model, kind)

        def state():
            s = np.empty(size)
            mujoco.mj_getState(raw.model, raw.data, s, kind)
            return s

        out, first = Rollout([state()], []), None
        for t in range(steps or self.horizon):
            obs, _, _, _, info = raw.step(actor(obs, t))
            out.states.append(state())
            out.success.append(bool(info["success"]))
            if first is None and out.success[-1]:
                first = t
            if first is not None and t - first >= SETTLE_STEPS:
                break
        return out

    def render(self, state: np.ndarray, camera: str = "corner") -> np.ndarray:
        import mujoco

        raw = self.raw
        cam = raw.model.camera(camera).id
        raw.mujoco_renderer.camera_id = cam
        mujoco.mj_setState(raw.model, raw.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(raw.model, raw.data)
        for site in raw._target_site_config:  # as step() does: goal markers sit at the targets
            raw._set_pos_site(*site)
        self.viewer.make_context_current()  # one GL context per env, several per process
        img = raw.render()
        # The corner cameras' up axis points down: their images come out rotated by 180° (a
        # vertical flip alone would leave them mirrored).
        upside_down = raw.data.cam_xmat[cam][7] < 0
        return np.ascontiguousarray(img[::-1, ::-1] if upside_down else img)

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class _Options:
    seed: int
    tasks: tuple
    cameras: tuple  # each episode is seen from one of them (balanced, seeded)
    size: int
    frames: int


@dataclass(frozen=True)
class _Plan:
    index: int
    task: str
    kind: str  # "success" or a failure mode
    split: str
    camera: str

    @property
    def name(self) -> str:
        return f"episode{self.index}"


def _shuffled(block, seed: int, salt: int, i: int):
    """Item i of `block` repeated, each repetition in its own seeded order."""
    order = _rng(seed, salt, i // len(block)).permutation(len(block))
    return block[order[i % len(block)]]


def _plan(opts: _Options, episodes: int) -> list[_Plan]:
    """Task, kind, split and camera of every episode. Each depends only on the seed and the
    episodes before it, so a longer build extends a shorter one; tasks, the mix and the cameras
    are balanced within every block, and splits within every kind (each split gets its share of
    every failure mode, so test accuracy per mode is not left to chance)."""
    plans, seen = [], {}
    for i in range(episodes):
        kind = _shuffled(_KIND_BLOCK, opts.seed, 2, i)
        j = seen[kind] = seen.get(kind, -1) + 1  # how many of this kind came before
        salt = 3 + 10 * (["success", *FAILURE_MODES].index(kind))
        plans.append(_Plan(i, _shuffled(opts.tasks, opts.seed, 1, i), kind,
                           _shuffled(_SPLIT_BLOCK, opts.seed, salt, j),
                           _shuffled(opts.cameras, opts.seed, 4, i)))
    return plans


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

    def _success(self, plan: _Plan) -> tuple[int, Rollout]:
        env = self.env(plan.task)
        for attempt in range(SUCCESS_TRIES):
            seed = rollout_seed(self.opts.seed, plan.index, attempt)
            run = env.rollout(seed, Actor(env.policy))
            if run.succeeded:
                return seed, run
        raise SpomError(f"task {plan.task}: the scripted expert did not succeed in "
                        f"{SUCCESS_TRIES} tries (episode {plan.index}); choose other --tasks")

    def _failure(self, plan: _Plan) -> tuple[int, str, Rollout]:
        """A rollout Meta-World says failed: the planned mode first, then the others."""
        env = self.env(plan.task)
        modes = [plan.kind] + [m for m in POLICY_FAILURES if m != plan.kind]
        attempt = 0
        for mode in modes:
            for _ in range(TRIES_PER_MODE):
                seed = rollout_seed(self.opts.seed, plan.index, attempt)
                attempt += 1
                rng = _rng(seed, 1)
                if mode == "early_stop":  # stop part of the way the expert takes on this seed
                    reference = env.rollout(seed, Actor(env.policy))
                    if reference.first_success is None:
                        continue
                    stop = max(1, int(rng.uniform(*STOP_FRACTION) * reference.first_success))
                    run = env.rollout(seed, Actor(env.policy, mode, rng, stop), stop + HOLD_STEPS)
                else:
                    run = env.rollout(seed, Actor(env.policy, mode, rng))
                if not run.succeeded:
                    return seed, mode, run
        raise SpomError(f"task {plan.task}: no failed rollout in {attempt} tries "
                        f"(episode {plan.index}); choose other --tasks")

    def make(self, plan: _Plan) -> dict:
        if plan.kind in POLICY_FAILURES:
            seed, mode, run = self._failure(plan)
        else:
            seed, run = self._success(plan)
            mode = None if plan.kind == "success" else plan.kind
        rng = _rng(seed, 2)
        swapped = mode == "instruction_swap"
        said = swap_task(plan.task, self.opts.tasks, rng) if swapped else plan.task
        env = self.env(plan.task)
        extra = {"task": plan.task, "source": "metaworld", "seed": seed, "failure_mode": mode,
                 "camera": plan.camera, "steps": run.steps, "instruction_task": said}
        # Only the frames kept are rendered: first and last, and K evenly spaced for the test.
        test = plan.split == "test"
        picks = np.linspace(0, run.steps, self.opts.frames if test else 2).round().astype(int)
        images = [env.render(run.states[i], plan.camera) for i in picks]
        if test:
            # the first frame at which the instruction is fulfilled; a swapped one never is
            hits = [k for k, i in enumerate(picks) if run.success_at(i)]
            extra["success_frame"] = hits[0] if hits and not swapped else None
        return {"name": plan.name, "split": plan.split, "instruction": paraphrase(said, rng),
                "label": mode is None, "extra": extra, "before": images[0], "after": images[-1],
                "frames": images if test else []}


_WORKER: _EpisodeMaker | None = None
_STOP = None  # set by the parent when the build is interrupted


def _worker_init(opts: _Options, stop) -> None:
    global _WORKER, _STOP
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _quiet_simulator()
    _WORKER, _STOP = _EpisodeMaker(opts), stop


def _worker_run(plans: list[_Plan]) -> list[dict]:
    results = []
    for p in plans:
        if _STOP.is_set():
            break
        results.append(_WORKER.make(p))
    return results


def _run_here(plans: list[_Plan], opts: _Options, save) -> None:
    maker = _EpisodeMaker(opts)
    try:
        with warnings.catch_warnings():
            _quiet_simulator()
            for p in plans:
                save([maker.make(p)])
    finally:
        maker.close()


def _run_parallel(units: list, opts: _Options, workers: int, save) -> None:
    # spawn: workers inherit no GL context or simulator state from this process. A process
    # pool (unlike multiprocessing.Pool) reports a worker that died instead of waiting forever.
    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    with ProcessPoolExecutor(workers, context, _worker_init, (opts, stop)) as pool:
        futures = [pool.submit(_worker_run, unit) for unit in units]
        try:
            for done in as_completed(futures):
                save(done.result())
        except BrokenProcessPool as e:
            raise SpomError("a Meta-World worker process died; when calling build_metaworld "
                            "from a script, put the call under `if __name__ == '__main__':`") from e
        except BaseException:  # e.g. Ctrl-C: workers stop after their current episode
            stop.set()
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _check_tasks(tasks) -> tuple:
    if tasks is None:
        return tuple(DEFAULT_TASKS)
    if isinstance(tasks, str):
        tasks = tasks.replace(",", " ").split()
    names = []
    for t in tasks:
        name = t[:-3] if t.endswith("-v3") else t
        if name not in INSTRUCTIONS:
            raise SpomError(f"unknown or unsupported Meta-World task {t!r} "
                            f"(supported: {', '.join(sorted(INSTRUCTIONS))})")
        if name not in names:
            names.append(name)
    if not names:
        raise SpomError("no Meta-World tasks given")
    return tuple(names)


def _check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low or \
            (high is not None and value > high):
        bound = f"between {low} and {high}" if high is not None else f"at least {low}"
        raise SpomError(f"--{name} must be an integer {bound} (got {value!r})")
    return value


def _card_build(out: Path) -> dict | None:
    try:
        return json.loads((out / CARD_NAME).read_text()).get("build")
    except (OSError, ValueError, AttributeError):
        return None


def build_metaworld(out, episodes: int = 200, tasks=None, camera: str | list[str] = "corner",
                    size: int = 224, seed: int = 0, workers: int = 2, frames: int = 16,
                    progress: bool = True) -> Path:
    """Build SP-MW at `out` (SP-RT-1 layout + card.json) and return `out`.

    Resumable: episodes already written are kept, so rerunning an interrupted build finishes it
    with the same result as an uninterrupted one; a larger `episodes` extends a finished build.
    Test-split episodes also get `frames` evenly spaced frames and `success_frame`.
    Several cameras: each episode (before and after alike) is seen from one of them.
    """
    cameras = (camera,) if isinstance(camera, str) else tuple(dict.fromkeys(camera))
    for c in cameras or ("",):
        if c not in CAMERAS:
            raise SpomError(f"unknown Meta-World camera {c!r} (known: {', '.join(CAMERAS)})")
    opts = _Options(seed=_check_int("seed", seed, 0), tasks=_check_tasks(tasks), cameras=cameras,
                    size=_check_int("size", size, 16, 4096),
                    frames=_check_int("frames", frames, 2, 1000))
    _check_int("episodes", episodes, 0, _MAX_EPISODES)
    _check_int("workers", workers, 1)
    out = Path(out)
    build = {"recipe": RECIPE_VERSION, "tasks": list(opts.tasks), "camera": cameras[0] if len(cameras) == 1 else list(cameras),
             "size": opts.size, "seed": opts.seed,
             "frames": opts.frames}
    writer = DatasetWriter(out)
    previous = _card_build(out) or {}
    if writer.info and {k: previous.get(k) for k in build} != build:
        raise SpomError(f"{out}: holds episodes of another build (different recipe, seed, tasks, "
                        f"camera, size or frames); use another --out folder or the original options")
    card = {"name": "SP-MW", "source": "metaworld",
            "build": {"episodes": max(episodes, previous.get("episodes", 0)), **build},
            "heldout_tasks": [t for t in DEFAULT_HELDOUT_TASKS if t not in opts.tasks]}
    writer.flush()  # an info.json from the start, even for an empty build
    write_card(out, card)  # records the options before the first episode, for resuming

    todo = [p for p in _plan(opts, episodes) if not writer.has(p.name)]
    # Episodes of one task travel together, so each worker builds fewer task envs.
    by_task = [[p for p in todo if p.task == t] for t in opts.tasks]
    units = [ps[i:i + _UNIT] for ps in by_task for i in range(0, len(ps), _UNIT)]
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc="SP-MW", unit="episode",
               disable=not progress)

    def save(results):
        for r in results:
            writer.write(r["name"], r["split"], r["instruction"], r["before"], r["after"],
                         r["label"], r["extra"], r["frames"])
            bar.update()

    try:
        with bar:
            if workers == 1 or len(units) <= 1:
                _run_here(todo, opts, save)
            else:
                _run_parallel(units, opts, min(workers, len(units)), save)
    finally:
        writer.flush()  # also on Ctrl-C: what was written is kept
    write_card(out, card)
    return out
