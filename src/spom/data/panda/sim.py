"""panda-gym 3 (Franka Panda on PyBullet) as SP-Panda uses it: seeded scripted rollouts whose
kinematic states are recorded, frames rendered afterwards with PyBullet's CPU TinyRenderer
from named fixed cameras."""

from __future__ import annotations

import ctypes
import importlib.util
import os
import sys
import warnings
from contextlib import contextmanager
from typing import Callable

import numpy as np

from spom.data.simulated import SETTLE_STEPS, Rollout
from spom.errors import SpomError

SIMULATOR = ("pybullet", "panda_gym", "gymnasium")  # the `panda` extra (pyproject.toml)
NO_SIMULATOR = "SP-Panda needs the simulator: pip install 'spom[panda]'"

# panda-gym's environment class of each task (end-effector control) and our horizon: longer
# than panda-gym's TimeLimit (50; Stack 100), which is tuned for learning, not for a scripted
# expert that must succeed and then hold.
TASKS = {"reach": "PandaReachEnv", "push": "PandaPushEnv", "slide": "PandaSlideEnv",
         "pick-and-place": "PandaPickAndPlaceEnv", "stack": "PandaStackEnv"}
HORIZON = {"reach": 50, "push": 100, "slide": 100, "pick-and-place": 100, "stack": 200}

# Fixed viewpoints: PyBullet's camera target (x, y, z), distance (m), yaw and pitch (degrees).
# The robot's base is at x = -0.6, the objects and goals within |x|, |y| <= 0.15 (slide's goals
# up to x = 0.55).
CAMERAS = {
    "front": ((-0.05, 0.0, 0.05), 0.75, 90.0, -30.0),    # facing the robot across the table
    "side": ((-0.05, 0.0, 0.05), 0.8, 0.0, -25.0),       # from the robot's right
    "corner": ((-0.05, 0.0, 0.05), 0.85, 45.0, -35.0),   # panda-gym's own render angle, closer
    "top": ((0.0, 0.0, 0.0), 0.75, 90.0, -80.0),         # looking down from the far side
    "left": ((-0.05, 0.0, 0.05), 0.85, 150.0, -35.0),    # from the robot's left, ahead of it
}
FOV = 60.0
LIGHT = (1.0, 1.0, 2.0)  # fixed light direction: renders do not depend on the camera chosen


def require_simulator() -> None:
    """A one-line SpomError where the simulator, an optional extra, is not installed (looked up,
    not imported: the parent of a parallel build never needs it loaded)."""
    if any(importlib.util.find_spec(m) is None for m in SIMULATOR):
        raise SpomError(NO_SIMULATOR)


@contextmanager
def _c_stdout_silenced():
    """File descriptor 1 to /dev/null while the block runs (C code's printf included; its
    buffer is flushed before the descriptor is restored)."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def quiet_simulator() -> None:
    """No gymnasium / panda-gym warning noise."""
    warnings.simplefilter("ignore")


class TaskEnv:
    """One panda-gym task: seeded resets from one saved initial state (so an episode does not
    depend on the episodes run before it in this process), scripted rollouts, frames rendered
    on demand."""

    def __init__(self, task: str, size: int = 224):
        require_simulator()
        try:
            import pybullet
            from panda_gym import envs
        except ModuleNotFoundError as e:  # installed, but one of its own dependencies is not
            raise SpomError(f"{NO_SIMULATOR} (no module named {e.name!r})") from None
        from spom.data.panda.experts import EXPERTS

        self.task, self.size, self.p = task, size, pybullet
        with _c_stdout_silenced():  # PyBullet prints its connection options (argv[i]=...) from C
            self.env = getattr(envs, TASKS[task])(render_mode="rgb_array", control_type="ee", renderer="Tiny")
        self.sim = self.env.sim
        self.client = self.sim.physics_client
        self.bodies = dict(self.sim._bodies_idx)
        self.robot = self.bodies["panda"]
        self.joints = list(range(self.client.getNumJoints(self.robot)))
        self.initial = self.client.saveState()  # every reset starts here: no velocities, contacts left over
        self.expert = EXPERTS[task]
        self.horizon = HORIZON[task]

    def reset(self, seed: int) -> dict:
        self.client.restoreState(self.initial)
        obs, _ = self.env.reset(seed=seed)
        return obs

    def state(self) -> np.ndarray:
        c = self.client
        poses = [np.r_[c.getBasePositionAndOrientation(b)[0], c.getBasePositionAndOrientation(b)[1]]
                 for b in self.bodies.values()]
        angles = [c.getJointState(self.robot, j)[0] for j in self.joints]
        return np.concatenate([*poses, angles])

    def is_success(self) -> bool:
        task = self.env.task
        return bool(task.is_success(task.get_achieved_goal(), task.get_goal()))

    def rollout(self, seed: int, actor: Callable[[dict, int], np.ndarray], steps: int | None = None) -> Rollout:
        """Run actor(observation, step) from the reset of `seed` for `steps` (default: the
        task's horizon), stopping SETTLE_STEPS after the first reported success, or where the
        actor sets `end`."""
        obs = self.reset(seed)
        out, first = Rollout([self.state()], [], [obs]), None
        for t in range(steps or self.horizon):
            obs, _, _, _, info = self.env.step(np.asarray(actor(obs, t), dtype=np.float32))
            out.states.append(self.state())
            out.observations.append(obs)
            out.success.append(bool(info["is_success"]))
            if first is None and out.success[-1]:
                first = t
            if first is not None and t - first >= SETTLE_STEPS:
                break
            if getattr(actor, "end", None) is not None and t >= actor.end:  # e.g. a dropped object settled
                break
        return out

    def render(self, state: np.ndarray, camera: str = "front") -> np.ndarray:
        """The frame of `state` from `camera` (TinyRenderer, CPU; no GL context needed)."""
        c, p = self.client, self.p
        k = 0
        for b in self.bodies.values():
            c.resetBasePositionAndOrientation(b, state[k:k + 3], state[k + 3:k + 7])
            k += 7
        for j in self.joints:
            c.resetJointState(self.robot, j, state[k])
            k += 1
        target, distance, yaw, pitch = CAMERAS[camera]
        view = c.computeViewMatrixFromYawPitchRoll(cameraTargetPosition=target, distance=distance, yaw=yaw,
                                                   pitch=pitch, roll=0, upAxisIndex=2)
        proj = c.computeProjectionMatrixFOV(fov=FOV, aspect=1.0, nearVal=0.05, farVal=10.0)
        _, _, rgba, _, _ = c.getCameraImage(width=self.size, height=self.size, viewMatrix=view,
                                            projectionMatrix=proj, shadow=1, lightDirection=LIGHT,
                                            renderer=p.ER_TINY_RENDERER)
        return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(self.size, self.size, 4)[..., :3])

    def close(self) -> None:
        self.env.close()
