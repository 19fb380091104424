"""What a judge is shown: turns of texts and images, the same for every backend, turned into
each API's wire format by backends.py and into a cache key here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Union

import numpy as np


@dataclass(frozen=True)
class SideBySide:
    """One image: before and after concatenated side by side (the InstructBLIP baseline)."""
    before: Path
    after: Path

    def render(self) -> np.ndarray:
        from PIL import Image

        from spom.data.images import load_rgb

        left, right = load_rgb(self.before), load_rgb(self.after)
        if right.shape[0] != left.shape[0]:  # the after image at the before image's height
            width = max(1, round(right.shape[1] * left.shape[0] / right.shape[0]))
            right = np.asarray(Image.fromarray(right).resize((width, left.shape[0]), Image.BICUBIC))
        return np.concatenate([left, right], axis=1)


Part = Union[str, Path, SideBySide]  # a text, an image file, or a concatenated pair


@dataclass(frozen=True)
class Turn:
    role: str  # "user" or "model" (the model's answer in a few-shot example)
    parts: tuple[Part, ...]


def images_of(turns: list[Turn]) -> list:
    return [p for t in turns for p in t.parts if not isinstance(p, str)]


def key_parts(turns: list[Turn], image_key: Callable[[Path], str]) -> list[str]:
    """Every text and every image's content hash, in order, with the turns' roles."""
    out = []
    for t in turns:
        out.append(f"role:{t.role}")
        for p in t.parts:
            if isinstance(p, str):
                out.append(f"text:{p}")
            elif isinstance(p, SideBySide):
                out.append(f"pair:{image_key(p.before)}|{image_key(p.after)}")
            else:
                out.append(f"image:{image_key(p)}")
    return out
