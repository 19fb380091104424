"""Batched feature extraction through the cache: only misses reach the backbone.

The backbone runs on its device (Backbone.to) at the chosen precision; while it encodes one
batch, a background thread reads and decodes the next batch's images and runs the backbone's
`prepare` (its preprocessing, where that is separate), so that work overlaps the compute. Features
come back to the CPU and are stored as float16.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from tqdm.auto import tqdm

from spom.backbones import Backbone
from spom.data.images import load_rgb
from spom.device import autocast
from spom.features.cache import FeatureCache, image_key, text_key

# Features are stored as float16 (half the disk and RAM); masks stay boolean.
_STORE_DTYPE = np.float16


def _to_store(t: torch.Tensor) -> np.ndarray:
    if t.dtype == torch.bool:
        return t.numpy()
    return t.float().numpy().astype(_STORE_DTYPE)  # bf16 has no numpy type


def cache_id(backbone: Backbone, precision: str = "fp32") -> str:
    """The feature cache's key for a backbone: its id, and the precision when not fp32 (bf16
    features differ from fp32 ones, so they never stand in for each other)."""
    return backbone.id if precision == "fp32" else f"{backbone.id}|{precision}"


def stored_shapes(backbone: Backbone) -> dict[str, tuple]:
    """The arrays of one item as the cache keeps them: each output (tokens × dim; a dim of 0 is
    not known before the first call) and the mask of each text output of several tokens."""
    shapes = dict(backbone.outputs)
    if backbone.kind == "text":
        shapes.update({f"{name}_mask": (tokens,) for name, (tokens, _) in backbone.outputs.items() if tokens > 1})
    return shapes


def prefetched(chunks: list, load):
    """(chunk, load(chunk)) in order, the next chunk loading in a thread meanwhile."""
    if not chunks:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="spom-prefetch") as pool:
        upcoming = pool.submit(load, chunks[0])
        for i, chunk in enumerate(chunks):
            batch = upcoming.result()
            if i + 1 < len(chunks):
                upcoming = pool.submit(load, chunks[i + 1])
            yield chunk, batch


def encode_cached(backbone: Backbone, items: list, cache: FeatureCache | None,
                  batch_size: int = 16, progress: bool = True, desc: str | None = None,
                  precision: str = "fp32") -> list[dict]:
    """items: image paths / arrays / PIL images (image backbones) or strings (text backbones).
    Returns one {output name: array} per item, in order. Duplicate contents are encoded once."""
    text = backbone.kind == "text"
    key_of = text_key if text else image_key
    bid = cache_id(backbone, precision)
    keys = [key_of(it) for it in items]
    shapes = stored_shapes(backbone)
    found: dict[str, dict] = {}
    todo: dict[str, object] = {}
    for key, it in zip(keys, items):
        if key in found or key in todo:
            continue
        hit = cache.get(bid, key, shapes) if cache is not None else None
        if hit is None:
            todo[key] = it
        else:
            found[key] = hit
    pending = list(todo.items())
    chunks = [pending[i:i + batch_size] for i in range(0, len(pending), batch_size)]

    def load(chunk):  # in the prefetch thread
        return backbone.prepare([it if text else load_rgb(it) for _, it in chunk])

    bar = tqdm(total=len(pending), desc=desc or f"features {backbone.id.split('@')[0]}",
               unit="item", disable=None if progress and pending else True, leave=False)
    for chunk, batch in prefetched(chunks, load):
        with autocast(backbone.device, precision):
            out = {name: t.cpu() for name, t in backbone.run(batch).items()}
        for j, (key, _) in enumerate(chunk):
            arrays = {name: _to_store(t[j]) for name, t in out.items()}
            if cache is not None:
                cache.put(bid, key, arrays)
            found[key] = arrays
        bar.update(len(chunk))
    bar.close()
    return [found[k] for k in keys]
