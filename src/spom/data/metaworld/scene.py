"""Per-episode scene randomisation of SP-MW (`--randomize none|light|full`): where the camera
is, how the scene is lit, and what the camera does to the image. Before and after (and the
frames) of one episode share all of it — a fixed camera is the task's premise — while episodes
differ. Every draw comes from the episode's own seeded generator, so a build stays a pure
function of its options.

Camera: a position offset, a small rotation about a random axis through the camera, and a
field-of-view factor, around the episode's named camera. Light: each light's diffuse and
ambient intensity scaled, its direction tilted. Image: rendered, then shrunk by a factor and
scaled back (a lower-resolution sensor), Gaussian blur, sensor noise, and JPEG compression at
a drawn quality. Orbit views (`--orbit-views K`): a camera placed anywhere around the table,
looking at its middle, away from the held-out cameras' directions. What the renderer fixes
when its GL context is made (shadow-map size, multisampling) cannot change per episode: every
build renders with sim.py's fast setting.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass

import numpy as np
from PIL import Image, ImageFilter

LEVELS = ("none", "light", "full")

# (low, high) of each draw per level; "none" draws nothing.
RANGES = {
    "light": {"shift_m": 0.03, "tilt_deg": 2.0, "fovy": (0.95, 1.05), "light": (0.8, 1.2), "light_tilt": 0.1,
              "downscale": (0.85, 1.0), "blur": (0.0, 0.5), "noise": (0.0, 2.0), "jpeg": (75, 95)},
    "full": {"shift_m": 0.10, "tilt_deg": 6.0, "fovy": (0.85, 1.15), "light": (0.5, 1.5), "light_tilt": 0.4,
             "downscale": (0.5, 1.0), "blur": (0.0, 1.2), "noise": (0.0, 5.0), "jpeg": (40, 95)},
}


@dataclass(frozen=True)
class Scene:
    """One episode's draws (recorded in its info.json as `scene`)."""
    level: str
    shift_m: tuple = (0.0, 0.0, 0.0)  # camera position offset, world frame
    tilt_axis: tuple = (0.0, 0.0, 1.0)
    tilt_deg: float = 0.0
    fovy_scale: float = 1.0
    light_scale: float = 1.0
    light_tilt: tuple = (0.0, 0.0, 0.0)  # added to each light's direction, then normalised
    downscale: float = 1.0
    blur: float = 0.0  # Gaussian radius, pixels
    noise: float = 0.0  # sensor noise std, 0-255 scale
    jpeg: int | None = None  # JPEG quality; None: no compression

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def draw_scene(level: str, g: np.random.Generator) -> Scene:
    if level == "none":
        return Scene("none")
    r = RANGES[level]
    axis = g.normal(size=3)
    shift = g.uniform(-1, 1, 3) * r["shift_m"]
    return Scene(level, tuple(round(float(x), 5) for x in shift),
                 tuple(round(float(x), 5) for x in axis / np.linalg.norm(axis)),
                 round(float(g.uniform(0, r["tilt_deg"])), 4), round(float(g.uniform(*r["fovy"])), 4),
                 round(float(g.uniform(*r["light"])), 4),
                 tuple(round(float(x), 4) for x in g.uniform(-1, 1, 3) * r["light_tilt"]),
                 round(float(g.uniform(*r["downscale"])), 4), round(float(g.uniform(*r["blur"])), 4),
                 round(float(g.uniform(*r["noise"])), 4), int(g.integers(r["jpeg"][0], r["jpeg"][1] + 1)))


# Where an orbit camera may be: around the middle of the table (where every task happens), at
# any azimuth at least AZIMUTH_GAP from a held-out camera's, so test-camera stays unseen.
ORBIT_TARGET = (0.0, 0.65, 0.05)
ORBIT_RANGES = {"elevation_deg": (15.0, 65.0), "distance_m": (1.0, 2.0), "fovy_deg": (40.0, 60.0), "target_jitter_m": 0.1}
AZIMUTH_GAP = 25.0


@dataclass(frozen=True)
class Orbit:
    """One orbit camera (recorded in its episode's info.json as `orbit`)."""
    azimuth_deg: float
    elevation_deg: float
    distance_m: float
    fovy_deg: float
    target: tuple

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, MuJoCo quaternion) of a camera looking at the target, the world's z up."""
        import mujoco

        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        back = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # camera z: away from the view
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.column_stack([right, up, back]).flatten())
        return np.asarray(self.target) + self.distance_m * back, quat

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def azimuth_of(position) -> float:
    """A camera position's azimuth around ORBIT_TARGET, degrees."""
    x, y = np.asarray(position)[:2] - np.asarray(ORBIT_TARGET)[:2]
    return float(np.degrees(np.arctan2(y, x)))


def draw_orbit(g: np.random.Generator, avoid_azimuths=()) -> Orbit:
    """An orbit camera at least AZIMUTH_GAP degrees in azimuth from each of `avoid_azimuths`."""
    while True:
        az = float(g.uniform(-180.0, 180.0))
        if all(abs((az - a + 180.0) % 360.0 - 180.0) >= AZIMUTH_GAP for a in avoid_azimuths):
            break
    jitter = g.uniform(-1, 1, 3) * ORBIT_RANGES["target_jitter_m"]
    return Orbit(round(az, 3), round(float(g.uniform(*ORBIT_RANGES["elevation_deg"])), 3),
                 round(float(g.uniform(*ORBIT_RANGES["distance_m"])), 4), round(float(g.uniform(*ORBIT_RANGES["fovy_deg"])), 3),
                 tuple(round(float(t + j), 4) for t, j in zip(ORBIT_TARGET, jitter)))


class Staged:
    """The scene's camera and lights set on a MuJoCo model for one render, put back after; an
    orbit puts the camera at its pose first."""

    def __init__(self, model, camera_id: int, scene: Scene, orbit: Orbit | None = None):
        self.model, self.cam, self.scene, self.orbit = model, camera_id, scene, orbit

    def __enter__(self):
        import mujoco

        m, s, c = self.model, self.scene, self.cam
        self.saved = (m.cam_pos[c].copy(), m.cam_quat[c].copy(), float(m.cam_fovy[c]), m.light_diffuse.copy(),
                      m.light_ambient.copy(), m.light_dir.copy())
        if self.orbit is not None:
            m.cam_pos[c], m.cam_quat[c] = self.orbit.pose()
            m.cam_fovy[c] = self.orbit.fovy_deg
        if s.level == "none":
            return self
        m.cam_pos[c] += np.asarray(s.shift_m)
        turn = np.zeros(4)
        mujoco.mju_axisAngle2Quat(turn, np.asarray(s.tilt_axis, dtype=np.float64), np.deg2rad(s.tilt_deg))
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, turn, m.cam_quat[c].copy())  # turned in the camera's parent frame
        m.cam_quat[c] = quat
        m.cam_fovy[c] = m.cam_fovy[c] * s.fovy_scale
        m.light_diffuse[:] = np.clip(m.light_diffuse * s.light_scale, 0, 1)
        m.light_ambient[:] = np.clip(m.light_ambient * s.light_scale, 0, 1)
        d = m.light_dir + np.asarray(s.light_tilt)
        m.light_dir[:] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        return self

    def __exit__(self, *exc):
        m, c = self.model, self.cam
        m.cam_pos[c], m.cam_quat[c], m.cam_fovy[c], m.light_diffuse[:], m.light_ambient[:], m.light_dir[:] = \
            self.saved
        return False


def camera_effects(image: np.ndarray, scene: Scene, g: np.random.Generator) -> np.ndarray:
    """What the episode's camera does to a rendered frame (g: this frame's noise)."""
    if scene.level == "none":
        return image
    im = Image.fromarray(image)
    w, h = im.size
    if scene.downscale < 1.0:
        small = (max(8, round(w * scene.downscale)), max(8, round(h * scene.downscale)))
        im = im.resize(small, Image.BILINEAR).resize((w, h), Image.BICUBIC)
    if scene.blur > 0:
        im = im.filter(ImageFilter.GaussianBlur(scene.blur))
    arr = np.asarray(im, dtype=np.float32)
    if scene.noise > 0:
        arr = arr + g.normal(0.0, scene.noise, arr.shape)
    im = Image.fromarray(np.clip(arr.round(), 0, 255).astype(np.uint8))
    if scene.jpeg is not None:
        buf = io.BytesIO()
        im.save(buf, format="JPEG", quality=scene.jpeg)
        im = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    return np.asarray(im)
