"""The Meta-World v3 simulator as SP-MW uses it: seeded scripted rollouts, frames rendered on
demand from the recorded states."""

from __future__ import annotations

import importlib.util
import os
import warnings
from typing import Callable

import numpy as np

from spom.data.metaworld.scene import Orbit, Scene, Staged, azimuth_of
from spom.data.simulated import SETTLE_STEPS, Rollout
from spom.errors import SpomError

CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")


SIMULATOR = ("gymnasium", "metaworld", "mujoco")  # the `sim` extra (pyproject.toml)
NO_SIMULATOR = "SP-MW needs the simulator: pip install 'spom[sim]'"


def require_simulator() -> None:
    """A one-line SpomError where the simulator, an optional extra, is not installed (looked up,
    not imported: the parent of a parallel build never needs it loaded)."""
    if any(importlib.util.find_spec(m) is None for m in SIMULATOR):
        raise SpomError(NO_SIMULATOR)


def quiet_simulator() -> None:
    """Offscreen rendering without a display, and no gymnasium/metaworld warning noise."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    warnings.simplefilter("ignore")


class TaskEnv:
    """One Meta-World v3 task: seeded resets, scripted rollouts, frames rendered on demand."""

    def __init__(self, task: str, size: int = 224, fast: bool = True):
        require_simulator()
        try:
            import gymnasium as gym
            import metaworld  # noqa: F401  (registers the Meta-World/* environments)
            from metaworld.policies import ENV_POLICY_MAP
        except ModuleNotFoundError as e:  # installed, but one of its own dependencies is not
            raise SpomError(f"{NO_SIMULATOR} (no module named {e.name!r})") from None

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

    def rollout(self, seed: int, actor: Callable[[np.ndarray, int], np.ndarray],
                steps: int | None = None) -> Rollout:
        """Run actor(observation, step) from the reset of `seed` for `steps` (default: the
        task's horizon), stopping SETTLE_STEPS after the first reported success."""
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

    def azimuth(self, camera: str) -> float:
        """A fixed camera's azimuth around the table's middle (scene.azimuth_of)."""
        return azimuth_of(self.raw.model.cam_pos[self.raw.model.camera(camera).id])

    def render(self, state: np.ndarray, camera: str = "corner", scene: Scene | None = None,
               orbit: Orbit | None = None) -> np.ndarray:
        """The frame of `state` from `camera` (or, given an orbit, from there), moved and lit
        as `scene` says (scene.py)."""
        import mujoco

        raw = self.raw
        cam = raw.model.camera("corner" if orbit else camera).id
        raw.mujoco_renderer.camera_id = cam
        with Staged(raw.model, cam, scene or Scene("none"), orbit):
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
