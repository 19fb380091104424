"""The SP-MW build: which episodes (the plan, spom.data.build) and Meta-World's hooks for making
them (spom.data.simulated: rollouts with their labels, rendered, in parallel workers).

Each episode is a pure function of (seed, episode index, options): its rollout seed, task, kind
and split are derived from them, so parallel workers and resumed builds give the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spom.data.build import (MAX_EPISODES, Plan, check_frames, check_int, continuing, heldout_task_episodes,
                             plan_episodes, previous_build, resumable_build, rng)
from spom.data.instructions import HELD_OUT_SENTENCES, INSTRUCTIONS, paraphrase, swap_task
from spom.data.metaworld.failures import POLICY_FAILURES, Actor, degraded_rollout
from spom.data.metaworld.scene import LEVELS, camera_effects, draw_orbit, draw_scene
from spom.data.metaworld.sim import CAMERAS, TaskEnv, quiet_simulator, require_simulator
from spom.data.simulated import ORBIT, BuildOptions, EpisodeMaker, check_cameras, check_tasks, write_episodes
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


@dataclass(frozen=True)
class _Options(BuildOptions):
    randomize: str = "none"  # scene.LEVELS
    heldout_tasks: tuple = ()  # tasks training never sees, episodes of them in split test-task


def _plan(opts: _Options, episodes: int) -> list[Plan]:
    """The build's episodes, then those of its held-out tasks."""
    return plan_episodes(opts.seed, episodes, opts.tasks, opts.cameras) + \
        (plan_episodes(opts.seed, heldout_task_episodes(episodes), opts.heldout_tasks, opts.cameras, series=1)
         if opts.heldout_tasks else [])


class _EpisodeMaker(EpisodeMaker):
    """SP-MW's hooks: Meta-World envs, its scripted policies, the degraded experts, the
    Meta-World sentences, renders under the episode's scene draws."""

    source = "metaworld"

    def new_env(self, task: str) -> TaskEnv:
        return TaskEnv(task, self.opts.size)

    def expert(self, env: TaskEnv) -> Actor:
        return Actor(env.policy)

    def failure_modes(self, plan: Plan) -> list[str]:
        return [plan.kind] + [m for m in POLICY_FAILURES if m != plan.kind]

    def degraded(self, env: TaskEnv, seed: int, mode: str):
        return degraded_rollout(env, seed, mode, rng(seed, 1))

    def swapped_task(self, task: str, words) -> str:
        # From the build's tasks only: a held-out task's sentence as a training negative would
        # teach that its sentences are failures (and change the episodes a build without it has).
        return swap_task(task, self.opts.tasks, words)

    def sentence(self, task: str, words) -> str:
        return paraphrase(task, words)

    def heldout_sentence(self, task: str) -> str:
        return HELD_OUT_SENTENCES[task]

    def render(self, env: TaskEnv, states: list, camera: str, key: int, view: int, extra: dict) -> list:
        """Under the episode's scene draws, recorded in extra["scene"] when randomised; an orbit
        view's camera drawn away from the held-out cameras, recorded in extra["orbit"]."""
        level = self.opts.randomize
        scene = draw_scene(level, rng(self.opts.seed, 5, key, view))
        noise = rng(self.opts.seed, 6, key, view)
        if level != "none":
            extra["scene"] = scene.to_dict()
        orbit = None
        if camera == ORBIT:
            orbit = draw_orbit(rng(self.opts.seed, 8, key, view), [env.azimuth(c) for c in self.opts.heldout_cameras])
            extra["orbit"] = orbit.to_dict()
        return [camera_effects(env.render(s, camera, scene, orbit), scene, noise) for s in states]


def _strip_v3(task: str) -> str:
    return task[:-3] if task.endswith("-v3") else task


def build_metaworld(out, episodes: int = 200, tasks=None, camera: str | list[str] = "corner",
                    size: int = 224, seed: int = 0, workers: int = 2, frames: int = 16,
                    progress: bool = True, randomize: str = "none", heldout_cameras=(), heldout_tasks=(),
                    extra_cameras=(), orbit_views: int = 0, heldout_paraphrases: bool = False) -> Path:
    """Build SP-MW at `out` (SP-RT-1 layout + card.json) and return `out`.

    Resumable: episodes already written are kept, so rerunning an interrupted build finishes it
    with the same result as an uninterrupted one; a larger `episodes` extends a finished build.
    Validation and test episodes also get `frames` evenly spaced frames and `success_frame`
    (frames 0: none).
    Several cameras: each episode (before and after alike) is seen from one of them.
    randomize (none, light, full): per-episode camera pose, light and camera-effect draws
    (scene.py), recorded in each info.json entry as `scene`. heldout_cameras: every test
    episode is also written, from one of these cameras (never a training one), before and after
    only, to the split `test-camera` (name `<episode>-heldout`, field `of_episode`).
    heldout_tasks: tasks training never sees; the build adds episodes of them (3 per 20 build
    episodes, the same mix) to the split `test-task` (names `task-episode<N>`).
    extra_cameras: every training episode is also written seen from each of these cameras (under
    its own scene draws), as one more training episode each (name `<episode>-<camera>`).
    orbit_views: and from this many cameras drawn around the table's middle (azimuth, elevation,
    distance, field of view, look-at point; scene.py), each at least scene.AZIMUTH_GAP degrees in
    azimuth from every held-out camera (names `<episode>-orbit<i>`, camera `orbit`, the draw in
    `orbit`).
    heldout_paraphrases: every test episode is also written, the same images and label, with its
    instruction task's held-out sentence (instructions.HELD_OUT_SENTENCES, which no other split
    uses) to the split `test-paraphrase` (name `<episode>-paraphrase`, field `of_episode`).
    """
    cameras, heldout, extra = check_cameras(camera, heldout_cameras, CAMERAS, "Meta-World", extra_cameras)
    unseen = check_tasks(heldout_tasks, (), INSTRUCTIONS, "Meta-World", "--heldout-tasks", _strip_v3)
    if randomize not in LEVELS:
        raise SpomError(f"--randomize must be one of {', '.join(LEVELS)} (got {randomize!r})")
    tasks = check_tasks(tasks, DEFAULT_TASKS, INSTRUCTIONS, "Meta-World", name=_strip_v3)
    opts = _Options(seed=check_int("seed", seed, 0), tasks=tasks, cameras=cameras,
                    size=check_int("size", size, 16, 4096),
                    frames=check_frames(frames), randomize=randomize, heldout_cameras=heldout,
                    heldout_tasks=unseen, extra_cameras=extra,
                    orbit_views=check_int("orbit-views", orbit_views, 0, 100),
                    heldout_paraphrases=bool(heldout_paraphrases))
    for t in set(opts.tasks) & set(unseen):
        raise SpomError(f"--heldout-tasks {t}: also a training task (--tasks); a held-out task is one training "
                        "never sees")
    check_int("episodes", episodes, 0, MAX_EPISODES)
    check_int("workers", workers, 1)
    require_simulator()  # before the output folder is made or any worker started
    out = Path(out)
    build_options = {**opts.record(RECIPE_VERSION),
                     # recorded where not the default, so builds made before these options still extend
                     **({"randomize": randomize} if randomize != "none" else {}),
                     **({"heldout_cameras": list(heldout)} if heldout else {}),
                     **({"heldout_tasks": list(unseen)} if unseen else {})}
    previous = previous_build(out) or {}
    card = {"name": "SP-MW", "source": "metaworld",
            "build": {"episodes": max(episodes, previous.get("episodes", 0)), **build_options},
            # the tasks training never saw: those of test-task, else the reliable ones left out
            "heldout_tasks": list(unseen) or [t for t in DEFAULT_HELDOUT_TASKS if t not in opts.tasks]}

    # held-out cameras, tasks and sentences, extra cameras and orbit views may be added later
    options = continuing(build_options, previous, ("heldout_cameras", "heldout_tasks", "extra_cameras", "orbit_views",
                                                   "heldout_paraphrases"))
    with resumable_build(out, card, "holds episodes of another build (different recipe, seed, tasks, camera, size, "
                         "frames, randomize, held-out cameras, tasks or sentences, extra cameras or orbit views); use another --out folder or the original options",
                         key=options) as writer:
        write_episodes(writer, _plan(opts, episodes), opts.tasks + opts.heldout_tasks, _EpisodeMaker, opts,
                       quiet_simulator, workers, progress, "SP-MW", "Meta-World")
    return out
