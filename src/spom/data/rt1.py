"""SP-RT-1 from RT-1 (`fractal20220817_data`), as released in RLDS or ported to LeRobot."""

from __future__ import annotations

from spom.data.recipe import RecipeConfig, build
from spom.errors import SpomError

# The LeRobot port keeps RT-1's one camera under this key and its reward as a frame column.
LEROBOT_CAMERA = "observation.images.image"
FORMATS = ("rlds", "lerobot")


def rt1_source(source, format: str = "rlds", split: str = "train", camera: str = LEROBOT_CAMERA,
               success_column: str | None = None):
    if format == "rlds":
        from spom.data.rlds import RLDSSource

        return RLDSSource(source, split=split)
    if format == "lerobot":
        from spom.data.lerobot import LeRobotSource

        src = LeRobotSource(source, camera=camera, success=success_column)
        src.kind = "rt1-lerobot"
        return src
    raise SpomError(f"--format must be one of {', '.join(FORMATS)} (got {format!r})")


def build_rt1(source, out, format: str = "rlds", config: RecipeConfig = RecipeConfig(),
              progress: bool = True, **source_options):
    """Build SP-RT-1 at `out` from an RT-1 folder; see spom.data.recipe for the recipe."""
    return build(rt1_source(source, format, **source_options), out, config, "SP-RT-1", progress)
