"""Frozen features of a set of samples, as in-memory tensors the decoder trains on.

Images: per source, before and after tensors N×T×D (grid sources pooled k×k). Instructions are
stored once per distinct text (U×L×D per language source, with a token mask), and each sample
points at its instruction by index, so an instruction can be swapped without re-encoding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from spom.encoders.registry import Backbone, create_backbone
from spom.encoders.representation import RepresentationConfig, split_source
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.features.extract import encode_cached


@dataclass
class FeatureTable:
    before: dict[str, torch.Tensor]  # source → N×T×D (SR, AR and NR sources)
    after: dict[str, torch.Tensor]
    texts: dict[str, torch.Tensor]  # language source → U×T×D
    text_mask: torch.Tensor  # U×(sum of language tokens), True = real token
    instructions: list[str]  # the U distinct instructions
    instr_idx: torch.Tensor  # N, index into instructions
    labels: torch.Tensor | None  # N (1 = success) or None when unlabelled

    def __len__(self) -> int:
        return len(self.instr_idx)


class Encoders:
    """The backbones a representation needs, created on first use and kept."""

    def __init__(self, rep: RepresentationConfig):
        self.rep = rep
        self._made: dict[str, Backbone] = {}

    def get(self, name: str) -> Backbone:
        if name not in self._made:
            self._made[name] = create_backbone(name)
        return self._made[name]

    def ids(self) -> dict[str, str]:
        return {n: self.get(n).id for n in self.rep.image_backbones() + self.rep.text_backbones()}


def _pool_grid(x: torch.Tensor, k: int) -> torch.Tensor:
    if k <= 1:
        return x
    n, t, d = x.shape
    side = int(round(t ** 0.5))
    g = x.transpose(1, 2).reshape(n, d, side, side)
    return F.avg_pool2d(g, k, ceil_mode=True).flatten(2).transpose(1, 2).contiguous()


def _stack(rows: list[dict], output: str) -> torch.Tensor:
    return torch.from_numpy(np.stack([r[output] for r in rows]).astype(np.float32))


def _image_sources(encoders: Encoders, images: list, cache, progress, desc) -> dict[str, torch.Tensor]:
    rep = encoders.rep
    out = {}
    for name in rep.image_backbones():
        rows = encode_cached(encoders.get(name), images, cache, progress=progress, desc=f"{desc} {name}")
        for src in rep.image_sources():
            bb, output = split_source(src)
            if bb == name:
                t = _stack(rows, output)
                out[src] = _pool_grid(t, rep.grid_pool) if output == "grid" else t
    return out


def _text_sources(encoders: Encoders, texts: list[str], sources: list[str], cache, progress):
    out, masks = {}, []
    for src in sources:
        name, output = split_source(src)
        rows = encode_cached(encoders.get(name), texts, cache, batch_size=64, progress=progress,
                             desc=f"text {name}")
        out[src] = _stack(rows, output)
        if f"{output}_mask" in rows[0]:
            masks.append(torch.from_numpy(np.stack([r[f"{output}_mask"] for r in rows])))
        else:
            masks.append(torch.ones(len(texts), out[src].shape[1], dtype=torch.bool))
    return out, torch.cat(masks, dim=1)


def build_features(encoders: Encoders, instructions: list[str], befores: list, afters: list,
                   labels: list | None = None, narratives: list[tuple[str, str]] | None = None,
                   cache: FeatureCache | None = None, progress: bool = True) -> FeatureTable:
    """befores/afters: image paths, PIL images or arrays. narratives: (before, after) texts per
    sample, needed when the representation has NR sources."""
    rep = encoders.rep
    for i, text in enumerate(instructions):
        if not isinstance(text, str) or not text.strip():
            raise SpomError(f"instruction {i}: empty or whitespace-only instruction")
    before = _image_sources(encoders, befores, cache, progress, "before")
    after = _image_sources(encoders, afters, cache, progress, "after")
    if rep.nr:
        if narratives is None or any(not b or not a for b, a in narratives):
            raise SpomError("this model uses narratives (NR): give narrative_before/narrative_after for every sample")
        nb, _ = _text_sources(encoders, [b for b, _ in narratives], rep.nr, cache, progress)
        na, _ = _text_sources(encoders, [a for _, a in narratives], rep.nr, cache, progress)
        before.update({f"nr:{k}": v for k, v in nb.items()})
        after.update({f"nr:{k}": v for k, v in na.items()})
    distinct = list(dict.fromkeys(instructions))
    index = {t: i for i, t in enumerate(distinct)}
    texts, mask = _text_sources(encoders, distinct, rep.language, cache, progress)
    y = None if labels is None else torch.tensor([int(bool(v)) for v in labels], dtype=torch.long)
    return FeatureTable(before, after, texts, mask, distinct,
                        torch.tensor([index[t] for t in instructions], dtype=torch.long), y)


def episode_features(encoders: Encoders, episodes, cache=None, progress=True) -> FeatureTable:
    narratives = None
    if encoders.rep.nr:
        narratives = [(e.extra.get("narrative_before"), e.extra.get("narrative_after")) for e in episodes]
    labels = [e.label for e in episodes]
    return build_features(encoders, [e.instruction for e in episodes], [e.before for e in episodes],
                          [e.after for e in episodes], None if None in labels else labels,
                          narratives, cache, progress)
