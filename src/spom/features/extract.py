"""Batched feature extraction through the cache: only misses reach the backbone.

The backbone runs on its device (Backbone.to) at the chosen precision; while it encodes one
batch, a background thread reads and decodes the next batch's images and runs the backbone's
`prepare` (its preprocessing, where that is separate), so that work overlaps the compute, where
a core is free for it (spom.threads.spare_core). Features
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
from spom.threads import spare_core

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


def prefetched(chunks: list, load, background: bool = True):
    """(chunk, load(chunk)) in order; with `background`, the next chunk loading in a thread
    meanwhile (worth it only where that thread has a core: spom.threads.spare_core)."""
    if not chunks:
        return
    if not background:
        for chunk in chunks:
            yield chunk, load(chunk)
        return
    with ThreadPoolExecutor(1, thread_name_prefix="spom-prefetch") as pool:
        upcoming = pool.submit(load, chunks[0])
        for i, chunk in enumerate(chunks):
            batch = upcoming.result()
            if i + 1 < len(chunks):
                upcoming = pool.submit(load, chunks[i + 1])
            yield chunk, batch


def run_prepared(backbone: Backbone, batch, precision: str = "fp32") -> list[dict]:
    """A prepared batch (backbone.prepare's) through the backbone at `precision`: per item its
    arrays as the cache stores them."""
    with autocast(backbone.device, precision):
        out = {name: t.cpu() for name, t in backbone.run(batch).items()}
    n = len(next(iter(out.values())))
    return [{name: _to_store(t[j]) for name, t in out.items()} for j in range(n)]


def encode_cached(backbone: Backbone, items: list, cache: FeatureCache | None,
                  batch_size: int = 16, progress: bool = True, desc: str | None = None,
                  precision: str = "fp32") -> list[dict]:
    """items: image paths / arrays / PIL images (image backbones) or strings (text backbones).
    Returns one {output name: array} per item, in order. Duplicate contents are encoded once.

    Distinct images (in order of first appearance) fall into fixed batches of batch_size, and a
    batch holding an image the cache lacks is computed whole: an image backbone's output depends
    on its batch's other members in the last bits (EfficientNet: ~1e-5), so this way an entry's
    bytes never depend on what an earlier (say, killed) run left in the cache."""
    text = backbone.kind == "text"
    key_of = text_key if text else image_key
    bid = cache_id(backbone, precision)
    keys = [key_of(it) for it in items]
    distinct: dict[str, object] = {}  # key → its first item
    for key, it in zip(keys, items):
        distinct.setdefault(key, it)
    shapes = stored_shapes(backbone)
    found: dict[str, dict] = {}
    if cache is not None:
        for key in distinct:
            hit = cache.get(bid, key, shapes)
            if hit is not None:
                found[key] = hit
    if text:  # texts: only the misses (an embedding API is paid per text; MiniLM's outputs
        # measured the same in any batch, padding masked)
        order = [(k, it) for k, it in distinct.items() if k not in found]
    else:
        order = list(distinct.items())
    chunks = [c for c in (order[i:i + batch_size] for i in range(0, len(order), batch_size))
              if any(key not in found for key, _ in c)]

    def load(chunk):  # in the prefetch thread
        return backbone.prepare([it if text else load_rgb(it) for _, it in chunk])

    bar = tqdm(total=len(distinct) - len(found), desc=desc or f"features {backbone.id.split('@')[0]}",
               unit="item", disable=None if progress and chunks else True, leave=False)
    for chunk, batch in prefetched(chunks, load, spare_core(backbone.device)):
        for (key, _), arrays in zip(chunk, run_prepared(backbone, batch, precision)):
            if key in found:  # computed again only for its batch's sake: the cached entry stays
                continue
            if cache is not None:
                cache.put(bid, key, arrays)
            found[key] = arrays
            bar.update(1)
    bar.close()
    return [found[k] for k in keys]
