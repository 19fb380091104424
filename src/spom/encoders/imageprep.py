"""Image preprocessing of the Hugging Face / CLIP families in PIL + numpy (no torchvision).

An `ImagePrep` holds what a family's image processor does: resize (to an exact size or the
shorter side to a length), optional center crop, rescale to [0, 1], normalise. `from_hf` reads
the settings from a model's `preprocessor_config.json`, so a backbone preprocesses exactly as
its own processor does (the tests compare against the transformers processors).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
import torch
from PIL import Image

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)
CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)
_RESAMPLE_NAMES = {0: "nearest", 1: "lanczos", 2: "bilinear", 3: "bicubic", 4: "box", 5: "hamming"}


@dataclass(frozen=True)
class ImagePrep:
    size: tuple[int, int] | None = None  # exact (height, width) resize ...
    shortest_edge: int | None = None  # ... or the shorter side to this length, aspect kept
    crop: tuple[int, int] | None = None  # center crop (height, width) after the resize
    resample: int = 3  # PIL code (3 = bicubic)
    mean: tuple[float, ...] = HALF
    std: tuple[float, ...] = HALF
    rescale: float = 1 / 255
    # transformers crops at floor((h - ch) / 2); torchvision (OpenAI CLIP) at round((h - ch) / 2).
    crop_rounding: str = "floor"

    @property
    def out_size(self) -> tuple[int, int]:
        return self.crop or self.size or (self.shortest_edge, self.shortest_edge)

    def tag(self) -> str:
        """Short, readable + exact name of these settings, for backbone ids (feature cache keys)."""
        h, w = self.out_size
        digest = hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:8]
        return f"{h}x{w}-{_RESAMPLE_NAMES.get(self.resample, self.resample)}-{digest}"

    def __call__(self, images: list[np.ndarray]) -> torch.Tensor:
        """RGB uint8 H×W×3 arrays → normalised float32 B×3×H×W."""
        h, w = self.out_size
        out = np.empty((len(images), h, w, 3), dtype=np.float32)
        for i, rgb in enumerate(images):
            out[i] = self._one(rgb)
        out = (out - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)
        return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()

    def _one(self, rgb: np.ndarray) -> np.ndarray:
        img = Image.fromarray(rgb)
        if self.size is not None:
            new_h, new_w = self.size
        else:  # the shorter side to shortest_edge, the longer one truncated (as both libraries do)
            iw, ih = img.size
            short, long = min(iw, ih), max(iw, ih)
            new_long = int(self.shortest_edge * long / short)
            new_h, new_w = (self.shortest_edge, new_long) if ih <= iw else (new_long, self.shortest_edge)
        if (new_h, new_w) != (img.height, img.width):
            img = img.resize((new_w, new_h), resample=self.resample)
        a = np.asarray(img)
        if self.crop is not None:
            a = _center_crop(a, self.crop, self.crop_rounding)
        return (a.astype(np.float64) * self.rescale).astype(np.float32)

    @staticmethod
    def from_hf(config: dict | None, default: "ImagePrep", int_size_is_square: bool) -> "ImagePrep":
        """Settings from a preprocessor_config.json dict; missing keys keep `default`.
        int_size_is_square: what a bare integer `size` means for this family (ViT/SigLIP: a square;
        CLIP and BiT/DINOv2: the shorter side), as in the family's processor class."""
        if not config:
            return default
        values = {}
        if "size" in config:
            size = config["size"]
            if isinstance(size, int):
                size = {"height": size, "width": size} if int_size_is_square else {"shortest_edge": size}
            if "shortest_edge" in size:
                values.update(size=None, shortest_edge=int(size["shortest_edge"]))
            else:
                values.update(size=(int(size["height"]), int(size["width"])), shortest_edge=None)
        crop = config.get("crop_size", default.crop)
        if isinstance(crop, int):
            crop = (crop, crop)
        elif isinstance(crop, dict):
            crop = (int(crop["height"]), int(crop["width"]))
        if not config.get("do_center_crop", default.crop is not None):
            crop = None
        values["crop"] = tuple(crop) if crop else None
        for key, field in (("resample", "resample"), ("rescale_factor", "rescale")):
            if key in config:
                values[field] = config[key]
        for key, field in (("image_mean", "mean"), ("image_std", "std")):
            if key in config:
                v = config[key]
                values[field] = tuple(float(x) for x in (v if isinstance(v, (list, tuple)) else [v] * 3))
        return _replace(default, **values)


def _replace(prep: ImagePrep, **values) -> ImagePrep:
    return ImagePrep(**{**asdict(prep), **values})


def _center_crop(a: np.ndarray, crop: tuple[int, int], rounding: str) -> np.ndarray:
    # The resize before it always leaves at least the crop size (crop <= size in every family config).
    ch, cw = crop
    h, w = a.shape[:2]
    if rounding == "round":
        top, left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))
    else:
        top, left = (h - ch) // 2, (w - cw) // 2
    return a[top:top + ch, left:left + cw]


def clip_prep(resolution: int = 224) -> ImagePrep:
    """OpenAI CLIP's own transform: Resize(res, bicubic) on the shorter side, CenterCrop(res)."""
    return ImagePrep(shortest_edge=resolution, crop=(resolution, resolution), resample=3,
                     mean=CLIP_MEAN, std=CLIP_STD, crop_rounding="round")
