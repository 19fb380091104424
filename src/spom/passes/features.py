"""`spom features`: every frozen feature a representation needs, into the cache that `spom train`
and `spom eval` read, ahead of them; what the cache holds already is skipped.

The work, in units that bound memory (a unit's arrays are written to the cache and dropped):
- each image backbone on the before and after images (and, if asked, the frames) of a chunk of
  episodes: its distinct images (by content, in order of first appearance) in fixed batches of
  16, a batch computed when it holds an image the cache lacks;
- a configured narrator on the same images of a chunk (the narrative cache), then the NR text
  backbones on the narratives it gave;
- each text backbone on the distinct instructions (and, for NR without a narrator, the
  dataset's narratives) of all the episodes, 1024 texts a unit, the missing ones 64 at a time.

The single-process pass here and the Ray pipeline (ray_pipeline.py) run the same units through
the same functions (read_images, encode_images, encode_texts, narrate_chunk), so their batches,
and the bytes of their cache entries, are the same, at the same --batch and torch thread count.
One exception: an image whose bytes are in two chunks is computed in the first chunk's batch in
one process, and in whichever chunk's comes first on Ray (the same values to float16 rounding).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from tqdm.auto import tqdm

from spom.data.images import load_rgb
from spom.features.cache import FeatureCache, image_key, text_key
from spom.features.extract import cache_id, prefetched, run_prepared, stored_shapes
from spom.passes.shard import chunked
from spom.representation.config import split_source
from spom.threads import spare_core

IMAGE_BATCH = 16  # encode_cached's default batch, as train and eval extract
TEXT_BATCH = 64  # as representation.assemble encodes texts
TEXT_CHUNK = 1024  # distinct texts a unit


@dataclass
class Counts:
    """Distinct items of one backbone (or the narrator): computed now, found in the cache, found
    corrupt (then recomputed: counted in computed too), failed (narrator only)."""
    computed: int = 0
    cached: int = 0
    corrupt: int = 0
    failed: int = 0

    def add(self, other: "Counts | dict") -> "Counts":
        other = other if isinstance(other, dict) else asdict(other)
        for k, v in other.items():
            setattr(self, k, getattr(self, k) + int(v))
        return self

    def line(self) -> str:
        s = f"{self.computed} computed, {self.cached} already cached"
        if self.corrupt:
            s += f", {self.corrupt} corrupt recomputed"
        if self.failed:
            s += f", {self.failed} failed (narrative missing)"
        return s


@dataclass
class Plan:
    """Which backbones a pass runs: image backbones (frozen ones: a fine-tuned backbone's images
    stay pixels), text backbones for instructions and for narratives, and the narrator."""
    images: list[str]
    language: list[str]
    nr: list[str]
    narrator: str | None

    @classmethod
    def of(cls, pool) -> "Plan":
        rep = pool.rep
        names = lambda sources: list(dict.fromkeys(split_source(s)[0] for s in sources))  # noqa: E731
        return cls([n for n in rep.image_backbones() if n not in pool.fine_tuned], names(rep.language),
                   names(rep.nr), rep.narrator if rep.nr else None)

    def texts(self, episodes) -> dict[str, list[str]]:
        """Text backbone → the distinct texts it embeds, in order of first appearance:
        instructions, and the dataset's narratives where NR has no narrator (a narrator's
        narratives are embedded by narrate_chunk)."""
        instructions = list(dict.fromkeys(e.instruction for e in episodes))
        narratives = [] if self.narrator or not self.nr else list(dict.fromkeys(
            t for e in episodes for t in (e.extra.get("narrative_before"), e.extra.get("narrative_after"))
            if isinstance(t, str) and t))
        out = {}
        for name in dict.fromkeys(self.language + self.nr):
            texts = (instructions if name in self.language else []) + (narratives if name in self.nr else [])
            out[name] = list(dict.fromkeys(texts))
        return out

    def text_units(self, chunks, universe) -> dict[str, list[list[str]]]:
        """Text backbone → its units: TEXT_CHUNK consecutive texts of all the selected episodes
        (`universe`, whatever the shard), those holding a text of `chunks`' episodes. Units of the
        whole selection make a text's batch the same in every shard and in a rerun."""
        mine = self.texts([e for c in chunks for e in c])
        out = {}
        for name, texts in self.texts(universe).items():
            wanted = set(mine[name])
            out[name] = [u for u in chunked(texts, TEXT_CHUNK) if wanted.intersection(u)]
        return out


def image_units(chunks, frames: bool = False) -> list[list[str]]:
    """Per chunk of episodes, its image paths: befores, afters, then frames if asked."""
    return [[str(e.before) for e in c] + [str(e.after) for e in c] + ([str(f) for e in c for f in e.frames]
                                                                       if frames else [])
            for c in chunks]


def _groups(missing: list[bool], size: int) -> list[range]:
    """The fixed batches (positions [size·g, size·g + size) of a unit's distinct items) holding
    an item to compute. A batch is always computed whole, with the same members, whatever the
    cache holds: a backbone's output for an item depends (in the last float16 digit) on the
    batch it ran in, so this makes an entry's bytes independent of which entries an earlier,
    interrupted run left, and of the order units run in."""
    batches = [range(i, min(i + size, len(missing))) for i in range(0, len(missing), size)]
    return [b for b in batches if any(missing[i] for i in b)]


def _lookup(cache: FeatureCache, bid: str, shapes: dict, keys: list[str]) -> tuple[list[bool], Counts]:
    """Per key: missing (no valid entry); and the counts of those found (a corrupt entry is
    removed by the cache and computed again)."""
    corrupt_before = cache.stats["corrupt"]
    missing = [cache.get(bid, key, shapes) is None for key in keys]
    return missing, Counts(cached=missing.count(False), corrupt=cache.stats["corrupt"] - corrupt_before)


def encode_batch(backbone, items: list, precision: str) -> list[dict]:
    """One batch (RGB arrays or texts) → per item its arrays as the cache stores them, as
    features.extract.encode_cached computes them."""
    return run_prepared(backbone, backbone.prepare(items), precision)


def read_images(cache: FeatureCache, bid: str, shapes: dict, paths: list[str]) -> tuple[list, Counts]:
    """A unit's distinct images (by content, in order of first appearance), looked up in the
    cache; the batches holding one to compute, decoded: [[(key, RGB array, missing)]]."""
    first: dict[str, str] = {}  # content key → the first path holding it
    for p in paths:
        first.setdefault(image_key(p), p)
    keys = list(first)
    missing, counts = _lookup(cache, bid, shapes, keys)
    return [[(keys[i], load_rgb(first[keys[i]]), missing[i]) for i in b]
            for b in _groups(missing, IMAGE_BATCH)], counts


def encode_images(backbone, batches: list, cache: FeatureCache, precision: str) -> int:
    """read_images' batches → the missing ones' cache entries; returns how many were written."""
    bid, written = cache_id(backbone, precision), 0
    for batch in batches:
        for (key, _, missing), arrays in zip(batch, encode_batch(backbone, [rgb for _, rgb, _ in batch], precision)):
            if missing:
                cache.put(bid, key, arrays)
                written += 1
    return written


def encode_texts(backbone, texts: list[str], cache: FeatureCache, precision: str) -> Counts:
    """Distinct texts → the missing ones' cache entries, the missing ones batched TEXT_BATCH at a
    time, as extract.encode_cached does (an embedding API is paid per text)."""
    bid = cache_id(backbone, precision)
    keys = [text_key(t) for t in texts]
    missing, counts = _lookup(cache, bid, stored_shapes(backbone), keys)
    todo = [i for i, m in enumerate(missing) if m]
    for start in range(0, len(todo), TEXT_BATCH):
        b = todo[start:start + TEXT_BATCH]
        for i, arrays in zip(b, encode_batch(backbone, [texts[i] for i in b], precision)):
            cache.put(bid, keys[i], arrays)
            counts.computed += 1
    return counts


def narrate_chunk(narrator, nr_backbones: dict, befores: list, afters: list, instructions: list[str],
                  cache: FeatureCache, precision: str) -> dict[str, Counts]:
    """The narrator on a chunk's before and after images (the narrative cache, with the prompt
    train asks it), then each NR text backbone (name → Backbone) on the narratives it gave."""
    from spom.narration.cache import NarrativeCache, narrate_images, narrative_cache_dir

    done = narrate_images(narrator, list(befores) + list(afters), list(instructions) * 2,
                          NarrativeCache(narrative_cache_dir(cache.root)), progress=False)
    c = done.counts
    out = {"narrator": Counts(computed=c["narrated"], cached=c["cached"], failed=c["failed"])}
    texts = list(dict.fromkeys(t for t in done.texts if t))
    for name, backbone in nr_backbones.items():
        out[name] = encode_texts(backbone, texts, cache, precision)
    return out


def features_pass(pool, chunks: list[list], cache: FeatureCache, universe=None, frames: bool = False,
                  progress: bool = True) -> dict[str, Counts]:
    """Every feature of pool's representation for the episodes of `chunks` into cache, in one
    process: backbone name (and "narrator") → Counts. universe: all the selected episodes, of
    which chunks may be a shard (default: the chunks' episodes). Reading and decoding the next
    chunk's images overlaps the backbone."""
    plan, counts = Plan.of(pool), {}
    if not chunks:
        return counts
    off = None if progress else True
    units = image_units(chunks, frames)
    for name in plan.images:
        backbone = pool.get(name)
        bid, shapes = cache_id(backbone, pool.precision), stored_shapes(backbone)
        c = counts.setdefault(name, Counts())
        for _, (batches, found) in tqdm(prefetched(units, lambda u: read_images(cache, bid, shapes, u),
                                                   spare_core(backbone.device)),
                                        total=len(units), desc=f"features {name}", unit="chunk", disable=off):
            c.add(found).computed += encode_images(backbone, batches, cache, pool.precision)
    if plan.narrator:
        nr = {name: pool.get(name) for name in plan.nr}
        for chunk in tqdm(chunks, desc="narratives", unit="chunk", disable=off):
            done = narrate_chunk(pool.narrator(), nr, [e.before for e in chunk], [e.after for e in chunk],
                                 [e.instruction for e in chunk], cache, pool.precision)
            for name, c in done.items():
                counts.setdefault(name, Counts()).add(c)
    universe = universe if universe is not None else [e for c in chunks for e in c]
    for name, text_units in plan.text_units(chunks, universe).items():
        c = counts.setdefault(name, Counts())
        for unit in tqdm(text_units, desc=f"text {name}", unit="chunk", disable=off):
            c.add(encode_texts(pool.get(name), unit, cache, pool.precision))
    return counts
