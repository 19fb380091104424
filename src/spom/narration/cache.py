"""Narratives on disk: one JSON file per (narrator id, image content hash, filled-in prompt).

An entry holds the description, or the reason the narrator failed for that image (a failure
entry): a later run neither re-asks a narrated image nor, unless told to retry failures, a failed
one. Writes are atomic and happen as each answer arrives, so an interrupted run resumes where it
stopped; an entry that cannot be written (a full or read-only disk) is a warning, once per cache,
and the run goes on with the answer in memory. An image whose narration failed has "narrative
missing" (the paper's Narrative Deficiency case); `representation/assemble.py` gives it zero NR
features instead of aborting.

The cache lives in the feature cache folder, under `narratives/`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from spom.apiclient import ApiError, ask_all
from spom.features.cache import image_key
from spom.jsoncache import JsonCache
from spom.narration.narrator import PAPER_PROMPT, NarrationError, Narrator, narrative_prompt


def narrative_cache_dir(feature_cache_root) -> Path:
    return Path(feature_cache_root) / "narratives"


class NarrativeCache(JsonCache):
    """{"text": ...} or {"error": ...} per (narrator id, image content hash, prompt)."""

    owner = "narrator"
    name = "narrative cache"
    lost = "images are narrated again next time"

    @staticmethod
    def key(narrator_id: str, img_key: str, prompt: str) -> str:
        return JsonCache.key(narrator_id, img_key, prompt)

    def valid(self, entry: dict) -> bool:
        return (isinstance(entry.get("text"), str) and bool(entry["text"].strip())) or isinstance(entry.get("error"), str)


@dataclass
class Narration:
    """Per item: its text (None: narrative missing) and the failure reason; counts over distinct
    (image, prompt) requests."""
    texts: list[str | None]
    errors: list[str | None]
    counts: dict[str, int] = field(default_factory=lambda: {"narrated": 0, "cached": 0, "failed": 0})

    def summary(self) -> str:
        c = self.counts
        return f"narrated {c['narrated']}, cached {c['cached']}, failed {c['failed']}"


def narrate_images(narrator: Narrator, images: list, instructions: list[str], cache: NarrativeCache | None,
                   retry_failed: bool = False, workers: int = 4, progress: bool = True,
                   template: str = PAPER_PROMPT) -> Narration:
    """Describe each image with the prompt for its instruction. One image's failure is recorded
    (in the cache too) and leaves its text None; a fatal API error (bad key, unknown model,
    server unreachable) stops the run, keeping every answer already cached."""
    prompts = [narrative_prompt(t, template) for t in instructions]
    keys = [NarrativeCache.key(narrator.id, image_key(img), p) for img, p in zip(images, prompts)]
    result: dict[str, dict] = {}
    todo: dict[str, tuple] = {}
    out = Narration([], [])
    for key, img, prompt in zip(keys, images, prompts):
        if key in result or key in todo:
            continue
        hit = cache.get(narrator.id, key) if cache is not None else None
        if hit is not None and not ("error" in hit and retry_failed):
            result[key] = hit
            out.counts["failed" if "error" in hit else "cached"] += 1
        else:
            todo[key] = (img, prompt)

    def ask(key: str) -> tuple[str, dict]:
        img, prompt = todo[key]
        try:
            return key, {"text": narrator.describe(img, prompt)}
        except ApiError as e:
            if e.fatal:
                raise
            return key, {"error": str(e)}
        except NarrationError as e:
            return key, {"error": str(e)}
        except RuntimeError as e:  # a local model's failure on this image (e.g. out of memory)
            return key, {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}

    def record(key: str, entry: dict) -> None:
        if cache is not None:
            cache.put(narrator.id, key, entry)
        result[key] = entry
        out.counts["failed" if "error" in entry else "narrated"] += 1
        bar.update(1)
        bar.set_postfix(failed=out.counts["failed"])

    if todo:
        narrator.check()
    bar = tqdm(total=len(todo), desc=f"narrate {narrator.id}", unit="image",
               disable=None if progress and todo else True, leave=False)
    try:
        ask_all(todo, ask, record, narrator.concurrent, workers)
    finally:
        bar.close()
    for key in keys:
        entry = result[key]
        out.texts.append(entry.get("text"))
        out.errors.append(entry.get("error"))
    return out


def narrate_dataset(ds, narrator: Narrator, cache_root, splits=None, retry_failed: bool = False,
                    workers: int = 4, progress: bool = True) -> tuple[Narration, Path]:
    """Narrate every before/after image of the episodes in `splits` (default: all) into the cache,
    then write `narrative_before` / `narrative_after` (null when the narrator failed, with the
    reason in `narrative_before_error` / `narrative_after_error`) and `narrator` into their info
    entries. Returns the narration and the info file written."""
    from spom.data.layout import DROP, update_info

    episodes = [e for s in (splits or list(ds.splits)) for e in ds.split(s)]
    images = [e.before for e in episodes] + [e.after for e in episodes]
    instructions = [e.instruction for e in episodes] * 2
    done = narrate_images(narrator, images, instructions, NarrativeCache(narrative_cache_dir(cache_root)),
                          retry_failed=retry_failed, workers=workers, progress=progress)
    n = len(episodes)
    fields = {}
    for i, e in enumerate(episodes):
        f = {"narrator": narrator.id}
        for side, j in (("before", i), ("after", n + i)):
            f[f"narrative_{side}"] = done.texts[j]
            f[f"narrative_{side}_error"] = done.errors[j] if done.errors[j] else DROP
        fields[e.id] = f
    return done, update_info(ds, fields)
