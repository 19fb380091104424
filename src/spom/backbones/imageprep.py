"""OpenAI CLIP's image transform in PIL + numpy (no torchvision), for the CLIP ResNet family.

The Hugging Face families preprocess through their own transformers image processors
(hf_vision.py). CLIP ResNet keeps this hand-written transform because OpenAI's CLIP used
torchvision: Resize(res, bicubic) of the shorter side, then CenterCrop(res), which starts the
crop at round((h - res) / 2) where transformers' CLIPImageProcessor takes floor(...) — one pixel
apart on an odd margin.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)
BICUBIC = 3  # PIL's code


@dataclass(frozen=True)
class CLIPTransform:
    resolution: int = 224

    def settings(self) -> dict:
        """What the transform does, as named in backbone ids (feature cache keys). The keys and
        their order are those of spom 0.1.0, so the ids of cached features stay the same."""
        r = self.resolution
        return {"size": None, "shortest_edge": r, "crop": [r, r], "resample": BICUBIC, "mean": list(CLIP_MEAN),
                "std": list(CLIP_STD), "rescale": 1 / 255, "crop_rounding": "round"}

    def tag(self) -> str:
        """Short, readable + exact name of these settings, e.g. '224x224-bicubic-<digest>'."""
        digest = hashlib.sha1(json.dumps(self.settings(), sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.resolution}x{self.resolution}-bicubic-{digest}"

    def __call__(self, images: list[np.ndarray]) -> torch.Tensor:
        """RGB uint8 H×W×3 arrays → normalised float32 B×3×res×res."""
        r = self.resolution
        out = np.empty((len(images), r, r, 3), dtype=np.float32)
        for i, rgb in enumerate(images):
            out[i] = self._one(rgb)
        out = (out - np.asarray(CLIP_MEAN, np.float32)) / np.asarray(CLIP_STD, np.float32)
        return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()

    def _one(self, rgb: np.ndarray) -> np.ndarray:
        r = self.resolution
        img = Image.fromarray(rgb)
        # The shorter side to r, the longer one truncated (as torchvision does).
        iw, ih = img.size
        new_long = int(r * max(iw, ih) / min(iw, ih))
        new_h, new_w = (r, new_long) if ih <= iw else (new_long, r)
        if (new_h, new_w) != (img.height, img.width):
            img = img.resize((new_w, new_h), resample=BICUBIC)
        a = np.asarray(img)
        top, left = int(round((new_h - r) / 2.0)), int(round((new_w - r) / 2.0))  # torchvision's CenterCrop
        a = a[top:top + r, left:left + r]
        return (a.astype(np.float64) * (1 / 255)).astype(np.float32)
