"""Assembly of the λ-representation for a set of samples: the FeatureTable the decoder reads.

Images: per slot key (layout.py), before and after tensors N×T×D, from the feature cache (grid
sources pooled k×k); a fine-tuned backbone's images instead enter as preprocessed pixels, and
the model computes their slots. Instructions are stored once per distinct text (U×L×D per
language source, with a token mask), and each sample points at its instruction by index, so an
instruction can be swapped without re-encoding. NR sources embed each image's narrative; an
image without one (its narrator failed: "narrative missing") gets zero NR vectors, which the
source's Linear maps to its bias alone: one fixed "no narrative" token the decoder learns.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from spom.data.images import load_rgb
from spom.errors import SpomError
from spom.features.cache import FeatureCache, image_key
from spom.features.extract import cache_id, encode_cached
from spom.features.store import FeatureStore, table_key
from spom.representation.config import split_source
from spom.representation.layout import TokenLayout, pixel_key, pooled_tokens, slot_key, slot_tensor
from spom.representation.pool import BackbonePool


# Samples assembled at a time into the feature store: the memory a store build needs.
STORE_CHUNK = 128


@dataclass
class FeatureTable:
    # slot key → N×T×D, or pixel_key(backbone) → N×C×H×W; a tensor, or a StoredArray (on disk,
    # read by row: features/store.py)
    before: dict[str, torch.Tensor]
    after: dict[str, torch.Tensor]
    texts: dict[str, torch.Tensor]  # language source → U×T×D
    text_mask: torch.Tensor  # U×(sum of language tokens), True = real token
    instructions: list[str]  # the U distinct instructions
    instr_idx: torch.Tensor  # N, index into instructions
    labels: torch.Tensor | None  # N (1 = success) or None when unlabelled
    layout: TokenLayout
    narratives_missing: int = 0  # images whose NR features are zero (no narrative)

    def __len__(self) -> int:
        return len(self.instr_idx)

    def rows(self, idx: torch.Tensor) -> "FeatureTable":
        """The table of samples idx (in memory; the instructions stay as they are)."""
        return dataclasses.replace(self, before={k: t[idx] for k, t in self.before.items()},
                                   after={k: t[idx] for k, t in self.after.items()}, instr_idx=self.instr_idx[idx],
                                   labels=None if self.labels is None else self.labels[idx])

    def batch(self, idx: torch.Tensor, instr: torch.Tensor | None = None):
        """The model's inputs for samples idx, asked their own instructions or `instr` (as many,
        or more with the model's image_rows: LambdaRepformer.forward)."""
        instr = self.instr_idx[idx] if instr is None else instr
        return ({k: t[idx] for k, t in self.before.items()}, {k: t[idx] for k, t in self.after.items()},
                {k: t[instr] for k, t in self.texts.items()}, self.text_mask[instr])


def _stack(rows: list[dict], output: str) -> torch.Tensor:
    return torch.from_numpy(np.stack([r[output] for r in rows]).astype(np.float32))


def _pixels(backbone, images: list, progress, desc) -> torch.Tensor:
    """A fine-tuned backbone's input: each image preprocessed once and kept in memory, as float16
    (half the memory; train and predict both go through here, so they see the same values)."""
    chunks = range(0, len(images), 64)
    return torch.cat([backbone.preprocess([load_rgb(im) for im in images[i:i + 64]]).half()
                      for i in tqdm(chunks, desc=desc, unit="batch", disable=None if progress else True, leave=False)])


def image_slots(pool: BackbonePool, images: list, cache, progress, desc) -> dict[str, torch.Tensor]:
    """The SR / AR slots of images (N×T×D per slot key; a fine-tuned backbone's pixels instead)."""
    rep = pool.rep
    out = {}
    for name in rep.image_backbones():
        if name in pool.fine_tuned:
            out[pixel_key(name)] = _pixels(pool.get(name), images, progress, f"{desc} {name} pixels")
            continue
        rows = encode_cached(pool.get(name), images, cache, progress=progress, desc=f"{desc} {name}",
                             precision=pool.precision)
        for src in rep.image_sources():
            bb, output = split_source(src)
            if bb == name:
                out[src] = slot_tensor({output: _stack(rows, output)}, output, rep.grid_pool)
    return out


def _text_sources(pool: BackbonePool, texts: list[str], sources: list[str], cache, progress):
    out, masks = {}, []
    for src in sources:
        name, output = split_source(src)
        rows = encode_cached(pool.get(name), texts, cache, batch_size=64, progress=progress,
                             desc=f"text {name}", precision=pool.precision)
        out[src] = _stack(rows, output)
        if f"{output}_mask" in rows[0]:
            masks.append(torch.from_numpy(np.stack([r[f"{output}_mask"] for r in rows])))
        else:
            masks.append(torch.ones(len(texts), out[src].shape[1], dtype=torch.bool))
    return out, torch.cat(masks, dim=1)


def _narratives(pool: BackbonePool, instructions, befores, afters, narratives, cache, progress,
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
    if gaps and pool.rep.narrator:
        from spom.narration.cache import NarrativeCache, narrate_images, narrative_cache_dir

        ncache = NarrativeCache(narrative_cache_dir(cache.root)) if cache is not None else None
        images = [(befores, afters)[side][i] for side, i in gaps]
        done = narrate_images(pool.narrator(), images, [instructions[i] for _, i in gaps], ncache,
                              progress=progress)
        for (side, i), text in zip(gaps, done.texts):
            texts[side][i] = text
    elif gaps and not missing_ok:
        raise SpomError("this model uses narratives (NR): give narrative_before/narrative_after for every sample")
    return texts[0], texts[1]


def _nr_slots(pool: BackbonePool, texts: list, cache, progress) -> dict[str, torch.Tensor]:
    """NR features; a missing narrative gets zero vectors (the "no narrative" token)."""
    present = [i for i, t in enumerate(texts) if t is not None]
    out, _ = _text_sources(pool, [texts[i] for i in present], pool.rep.nr, cache, progress) \
        if present else ({}, None)
    known = pool.layout.image_shapes() if pool.layout is not None else {}
    full = {}
    for src in pool.rep.nr:
        key, (name, output) = slot_key("nr", src), split_source(src)
        if src in out:
            shape = tuple(out[src].shape[1:])
        else:
            shape = tuple(known.get(key) or pool.get(name).outputs[output])
        if not all(shape):
            raise SpomError(f"NR source {src}: no narrative to embed and its size is unknown")
        full[key] = torch.zeros(len(texts), *shape)
        if src in out:
            full[key][present] = out[src]
    return full


def _layout(pool: BackbonePool, before: dict, texts: dict) -> TokenLayout:
    """The table's token layout: shapes as the features have them; a fine-tuned backbone's slots
    as its outputs will be, pooled."""
    k = pool.rep.grid_pool

    def shape_of(slot, source):
        key = slot_key(slot, source)
        if slot == "language":
            return tuple(texts[key].shape[1:])
        if key in before:
            return tuple(before[key].shape[1:])
        name, output = split_source(source)
        tokens, dim = pool.get(name).outputs[output]
        return pooled_tokens(tokens, output, k), dim

    return TokenLayout.build(pool.rep, shape_of, pool.fine_tuned)


def _side(pool: BackbonePool, images: list, nr_texts: list | None, cache, progress, desc) -> dict[str, torch.Tensor]:
    """One side's (before or after) image slots of these samples, in memory."""
    out = image_slots(pool, images, cache, progress, desc)
    if pool.rep.nr:
        out.update(_nr_slots(pool, nr_texts, cache, progress))
    return out


def _stored_side(pool: BackbonePool, images: list, nr_texts: list | None, cache, store: FeatureStore,
                 progress, desc) -> dict:
    """One side's slots from the feature store: its table found again when nothing it depends on
    changed, else assembled chunk by chunk into a new one (memory: one chunk)."""
    rep = pool.rep
    key = table_key({"backbones": {n: cache_id(pool.get(n), pool.precision) for n in
                                   rep.image_backbones() + (rep.text_backbones() if rep.nr else [])},
                     "representation": {"image": rep.image_sources(), "nr": rep.nr, "grid_pool": rep.grid_pool},
                     "fine_tuned": sorted(pool.fine_tuned),
                     "images": [image_key(im) for im in images], "narratives": nr_texts})
    table = store.open(key)
    if table is not None:
        return table
    starts = range(0, len(images), STORE_CHUNK)
    bar = tqdm(starts, desc=f"{desc} features → store", unit="chunk", disable=None if progress else True, leave=False)
    chunks = (_side(pool, images[i:i + STORE_CHUNK], nr_texts and nr_texts[i:i + STORE_CHUNK], cache, False, desc)
              for i in bar)
    return store.write(key, len(images), chunks)


def build_features(pool: BackbonePool, instructions: list[str], befores: list, afters: list,
                   labels: list | None = None, narratives: list[tuple[str | None, str | None]] | None = None,
                   cache: FeatureCache | None = None, progress: bool = True,
                   missing_ok: bool = False, store: FeatureStore | None = None) -> FeatureTable:
    """befores/afters: image paths, PIL images or arrays. narratives: (before, after) texts per
    sample, needed when the representation has NR sources and no narrator; missing_ok: a None
    text is a recorded narrator failure (zero NR features), not an error. store: keep the image
    slots on disk there (features/store.py) instead of in memory."""
    rep = pool.rep
    for i, text in enumerate(instructions):
        if not isinstance(text, str) or not text.strip():
            raise SpomError(f"instruction {i}: empty or whitespace-only instruction")
    tb = ta = None
    missing = 0
    if rep.nr:
        tb, ta = _narratives(pool, instructions, befores, afters, narratives, cache, progress, missing_ok)
        missing = sum(t is None for t in tb + ta)
    if store is None:
        before = _side(pool, befores, tb, cache, progress, "before")
        after = _side(pool, afters, ta, cache, progress, "after")
    else:
        before = _stored_side(pool, befores, tb, cache, store, progress, "before")
        after = _stored_side(pool, afters, ta, cache, store, progress, "after")
    distinct = list(dict.fromkeys(instructions))
    index = {t: i for i, t in enumerate(distinct)}
    texts, mask = _text_sources(pool, distinct, rep.language, cache, progress)
    y = None if labels is None else torch.tensor([int(bool(v)) for v in labels], dtype=torch.long)
    return FeatureTable(before, after, texts, mask, distinct,
                        torch.tensor([index[t] for t in instructions], dtype=torch.long), y,
                        _layout(pool, before, texts), missing)


def estimated_bytes(pool: BackbonePool, n: int) -> int:
    """Memory an in-memory table of n samples takes for its image slots (before and after), from
    the backbones' declared output sizes (an unknown width counted as 1024)."""
    rep, per_image = pool.rep, 0
    for src in rep.image_sources() + rep.nr:
        name, output = split_source(src)
        if name in pool.fine_tuned:
            per_image += 3 * 224 * 224 * 2  # float16 pixels
            continue
        tokens, dim = pool.get(name).outputs[output]
        per_image += pooled_tokens(tokens, output, rep.grid_pool) * (dim or 1024) * 4
    return 2 * n * per_image


def episode_features(pool: BackbonePool, episodes, cache=None, progress=True, store=None) -> FeatureTable:
    """With NR and no narrator, every episode must carry both narrative fields; a null one is a
    narrator failure recorded by `spom narrate` (narrative missing). A configured narrator
    narrates every image itself (cached), so train and predict see the same narrator's text."""
    narratives = None
    if pool.rep.nr and not pool.rep.narrator:
        for e in episodes:
            if "narrative_before" not in e.extra or "narrative_after" not in e.extra:
                raise SpomError(f"{e.id}: no narrative_before / narrative_after, which this model's NR "
                                "needs (run `spom narrate`, or configure a narrator)")
        narratives = [(e.extra["narrative_before"], e.extra["narrative_after"]) for e in episodes]
    labels = [e.label for e in episodes]
    return build_features(pool, [e.instruction for e in episodes], [e.before for e in episodes],
                          [e.after for e in episodes], None if None in labels else labels,
                          narratives, cache, progress, missing_ok=True, store=store)
