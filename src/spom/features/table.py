"""Frozen features of a set of samples, as in-memory tensors the decoder trains on.

Images: per source, before and after tensors N×T×D (grid sources pooled k×k). Instructions are
stored once per distinct text (U×L×D per language source, with a token mask), and each sample
points at its instruction by index, so an instruction can be swapped without re-encoding.
NR sources embed each image's narrative; an image without one (its narrator failed: "narrative
missing") gets zero NR vectors, and the table counts them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from spom.data.images import load_rgb
from spom.backbones import Backbone, create_backbone
from spom.encoders.representation import RepresentationConfig, split_source
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.features.extract import encode_cached

PIXELS = "pixels:"  # "pixels:<backbone>": a fine-tuned backbone's preprocessed images, N×C×H×W


@dataclass
class FeatureTable:
    before: dict[str, torch.Tensor]  # source → N×T×D (SR, AR and NR sources), or PIXELS + backbone
    after: dict[str, torch.Tensor]
    texts: dict[str, torch.Tensor]  # language source → U×T×D
    text_mask: torch.Tensor  # U×(sum of language tokens), True = real token
    instructions: list[str]  # the U distinct instructions
    instr_idx: torch.Tensor  # N, index into instructions
    labels: torch.Tensor | None  # N (1 = success) or None when unlabelled
    narratives_missing: int = 0  # images whose NR features are zero (no narrative)

    def __len__(self) -> int:
        return len(self.instr_idx)


class Encoders:
    """The backbones a representation needs, created on first use and kept. Image backbones in
    `unfrozen` are fine-tuned (finetune.py): their images stay pixels, never cached features."""

    def __init__(self, rep: RepresentationConfig, unfrozen=()):
        self.rep = rep
        self.unfrozen = set(unfrozen)
        self._made: dict[str, Backbone] = {}
        self._narrator = None
        # Feature shapes a checkpoint recorded (source → (tokens, dim)): the size of an NR source
        # when no narrative of a batch could be embedded.
        self.shapes: dict[str, tuple[int, int]] = {}

    def get(self, name: str) -> Backbone:
        if name not in self._made:
            self._made[name] = create_backbone(name)
        return self._made[name]

    def narrator(self):
        if self._narrator is None:
            from spom.narration import create_narrator

            self._narrator = create_narrator(self.rep.narrator)
        return self._narrator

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


def _pixels(backbone: Backbone, images: list, progress, desc) -> torch.Tensor:
    """A fine-tuned backbone's input: each image preprocessed once and kept in memory, as float16
    (half the memory; train and predict both go through here, so they see the same values)."""
    chunks = range(0, len(images), 64)
    return torch.cat([backbone.preprocess([load_rgb(im) for im in images[i:i + 64]]).half()
                      for i in tqdm(chunks, desc=desc, unit="batch", disable=not progress, leave=False)])


def _image_sources(encoders: Encoders, images: list, cache, progress, desc) -> dict[str, torch.Tensor]:
    rep = encoders.rep
    out = {}
    for name in rep.image_backbones():
        if name in encoders.unfrozen:
            out[PIXELS + name] = _pixels(encoders.get(name), images, progress, f"{desc} {name} pixels")
            continue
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


def _narratives(encoders: Encoders, instructions, befores, afters, narratives, cache, progress,
                missing_ok: bool) -> tuple[list, list]:
    """Before and after texts per sample (None: narrative missing). Texts the caller lacks come
    from the configured narrator (through the narrative cache), else are an error unless
    missing_ok (a dataset that recorded the narrator's failures)."""
    pairs = narratives if narratives is not None else [(None, None)] * len(instructions)
    texts = [[b or None for b, _ in pairs], [a or None for _, a in pairs]]
    for i, pair in enumerate(zip(*texts)):
        if any(t is not None and not isinstance(t, str) for t in pair):
            raise SpomError(f"sample {i}: narrative_before / narrative_after must be text or null")
    gaps = [(side, i) for side in (0, 1) for i in range(len(pairs)) if texts[side][i] is None]
    if gaps and encoders.rep.narrator:
        from spom.narration.cache import NarrativeCache, narrate_images, narrative_cache_dir

        ncache = NarrativeCache(narrative_cache_dir(cache.root)) if cache is not None else None
        images = [(befores, afters)[side][i] for side, i in gaps]
        done = narrate_images(encoders.narrator(), images, [instructions[i] for _, i in gaps], ncache,
                              progress=progress)
        for (side, i), text in zip(gaps, done.texts):
            texts[side][i] = text
    elif gaps and not missing_ok:
        raise SpomError("this model uses narratives (NR): give narrative_before/narrative_after for every sample")
    return texts[0], texts[1]


def _nr_sources(encoders: Encoders, texts: list, cache, progress) -> dict[str, torch.Tensor]:
    """NR features; a missing narrative gets zero vectors, which the source's Linear maps to its
    bias alone: one fixed "no narrative" token the decoder learns to read as such."""
    present = [i for i, t in enumerate(texts) if t is not None]
    out, _ = _text_sources(encoders, [texts[i] for i in present], encoders.rep.nr, cache, progress) \
        if present else ({}, None)
    full = {}
    for src in encoders.rep.nr:
        name, output = split_source(src)
        if src in out:
            shape = tuple(out[src].shape[1:])
        else:
            shape = tuple(encoders.shapes.get(f"nr:{src}") or encoders.get(name).outputs[output])
        if not all(shape):
            raise SpomError(f"NR source {src}: no narrative to embed and its size is unknown")
        full[f"nr:{src}"] = torch.zeros(len(texts), *shape)
        if src in out:
            full[f"nr:{src}"][present] = out[src]
    return full


def build_features(encoders: Encoders, instructions: list[str], befores: list, afters: list,
                   labels: list | None = None, narratives: list[tuple[str | None, str | None]] | None = None,
                   cache: FeatureCache | None = None, progress: bool = True,
                   missing_ok: bool = False) -> FeatureTable:
    """befores/afters: image paths, PIL images or arrays. narratives: (before, after) texts per
    sample, needed when the representation has NR sources and no narrator; missing_ok: a None
    text is a recorded narrator failure (zero NR features), not an error."""
    rep = encoders.rep
    for i, text in enumerate(instructions):
        if not isinstance(text, str) or not text.strip():
            raise SpomError(f"instruction {i}: empty or whitespace-only instruction")
    before = _image_sources(encoders, befores, cache, progress, "before")
    after = _image_sources(encoders, afters, cache, progress, "after")
    missing = 0
    if rep.nr:
        tb, ta = _narratives(encoders, instructions, befores, afters, narratives, cache, progress, missing_ok)
        missing = sum(t is None for t in tb + ta)
        before.update(_nr_sources(encoders, tb, cache, progress))
        after.update(_nr_sources(encoders, ta, cache, progress))
    distinct = list(dict.fromkeys(instructions))
    index = {t: i for i, t in enumerate(distinct)}
    texts, mask = _text_sources(encoders, distinct, rep.language, cache, progress)
    y = None if labels is None else torch.tensor([int(bool(v)) for v in labels], dtype=torch.long)
    return FeatureTable(before, after, texts, mask, distinct,
                        torch.tensor([index[t] for t in instructions], dtype=torch.long), y, missing)


def episode_features(encoders: Encoders, episodes, cache=None, progress=True) -> FeatureTable:
    """With NR and no narrator, every episode must carry both narrative fields; a null one is a
    narrator failure recorded by `spom narrate` (narrative missing). A configured narrator
    narrates every image itself (cached), so train and predict see the same narrator's text."""
    narratives = None
    if encoders.rep.nr and not encoders.rep.narrator:
        for e in episodes:
            if "narrative_before" not in e.extra or "narrative_after" not in e.extra:
                raise SpomError(f"{e.id}: no narrative_before / narrative_after, which this model's NR "
                                "needs (run `spom narrate`, or configure a narrator)")
        narratives = [(e.extra["narrative_before"], e.extra["narrative_after"]) for e in episodes]
    labels = [e.label for e in episodes]
    return build_features(encoders, [e.instruction for e in episodes], [e.before for e in episodes],
                          [e.after for e in episodes], None if None in labels else labels,
                          narratives, cache, progress, missing_ok=True)
