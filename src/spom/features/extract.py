"""Batched feature extraction through the cache: only misses reach the backbone."""

from __future__ import annotations

import numpy as np
import torch
from tqdm.auto import tqdm

from spom.data.images import load_rgb
from spom.backbones import Backbone
from spom.features.cache import FeatureCache, image_key, text_key

# Features are stored as float16 (half the disk and RAM); masks stay boolean.
_STORE_DTYPE = np.float16


def _to_store(t: torch.Tensor) -> np.ndarray:
    a = t.numpy()
    return a if a.dtype == np.bool_ else a.astype(_STORE_DTYPE)


def encode_cached(backbone: Backbone, items: list, cache: FeatureCache | None,
                  batch_size: int = 16, progress: bool = True, desc: str | None = None) -> list[dict]:
    """items: image paths / arrays / PIL images (image backbones) or strings (text backbones).
    Returns one {output name: array} per item, in order. Duplicate contents are encoded once."""
    key_of = text_key if backbone.kind == "text" else image_key
    keys = [key_of(it) for it in items]
    found: dict[str, dict] = {}
    todo: dict[str, object] = {}
    for key, it in zip(keys, items):
        if key in found or key in todo:
            continue
        hit = cache.get(backbone.id, key) if cache is not None else None
        if hit is None:
            todo[key] = it
        else:
            found[key] = hit
    pending = list(todo.items())
    bar = tqdm(total=len(pending), desc=desc or f"features {backbone.id.split('@')[0]}",
               unit="item", disable=not progress or not pending, leave=False)
    for start in range(0, len(pending), batch_size):
        chunk = pending[start:start + batch_size]
        batch = [it if backbone.kind == "text" else load_rgb(it) for _, it in chunk]
        out = backbone.encode(batch)
        for j, (key, _) in enumerate(chunk):
            arrays = {name: _to_store(t[j]) for name, t in out.items()}
            if cache is not None:
                cache.put(backbone.id, key, arrays)
            found[key] = arrays
        bar.update(len(chunk))
    bar.close()
    return [found[k] for k in keys]
