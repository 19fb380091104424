"""`spom data mix`: several datasets (e.g. SP-MW and SP-Panda builds) as one, each episode
keeping its task and recording its platform.

Episodes are renamed `<platform>-<episode>` (a second source of one platform: `<platform>2-...`),
and get `platform` (the simulator or source they come from) and `mixed_from` (their name in
the source). Splits are kept, held-out ones included. With `test_platform`, that platform is
held out whole: a model trained on the mix never sees it, so each of its rollouts is a zero-shot
test. Its train, valid and test episodes become the split `test-platform`, once each as its own
camera saw them (its held-out and extra-camera copies are left out); a model trained on the
platform itself is compared on the test episodes among them (`mixed_from`).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from tqdm import tqdm

from spom.data.build import previous_build, resumable_build
from spom.data.card import CARD_NAME
from spom.data.io import read_json
from spom.data.layout import fingerprint, read_dataset
from spom.errors import SpomError

PLATFORM_SPLIT = "test-platform"


def platform_of(ds) -> str:
    """The platform a dataset's episodes come from: the `source` its builder recorded (the
    episodes' own, else card.json's), else the folder's name."""
    sources = {e.extra.get("source") for e in ds.all_episodes()} - {None}
    if len(sources) == 1:
        return str(sources.pop())
    try:
        card = read_json(ds.root / CARD_NAME)
    except SpomError:
        card = {}
    source = card.get("source") if isinstance(card, dict) else None
    return str(source) if isinstance(source, str) and source else ds.root.resolve().name


def _tags(platforms: list[str]) -> list[str]:
    """Each source's name prefix: its platform, numbered from the second source of one platform."""
    tags, seen = [], {}
    for p in platforms:
        seen[p] = seen.get(p, 0) + 1
        tags.append(p if seen[p] == 1 else f"{p}{seen[p]}")
    return tags


def mix_datasets(sources, out, test_platform: str | None = None, link: bool = False,
                 progress: bool = True, replace_stale: bool = False) -> Path:
    """Write the datasets at `sources` as one dataset at `out` (SP-RT-1 layout + card.json) and
    return `out`. Resumable like every build; a rerun with other sources, or sources whose
    contents changed since, is refused, or with replace_stale (a folder only the caller writes,
    such as the demo's) written anew."""
    sources = [Path(s) for s in sources]
    if len(sources) < 2:
        raise SpomError("spom data mix needs at least two datasets")
    if len({s.resolve() for s in sources}) < len(sources):
        raise SpomError("spom data mix: a dataset is given twice")
    out = Path(out)
    for s in sources:
        if s.resolve() == out.resolve() or out.resolve().is_relative_to(s.resolve()):
            raise SpomError(f"{out}: inside the source dataset {s}; write the mix elsewhere")
    datasets = [read_dataset(s, strict=True) for s in sources]
    platforms = [platform_of(ds) for ds in datasets]
    if test_platform is not None:
        if test_platform not in platforms:
            raise SpomError(f"--test-platform {test_platform}: no source comes from it (platforms: "
                            f"{', '.join(dict.fromkeys(platforms))})")
        if set(platforms) == {test_platform}:
            raise SpomError(f"--test-platform {test_platform}: every source comes from it; nothing is left to train on")
    tags = _tags(platforms)
    card = {"name": "mix", "source": "mix",
            "build": {"sources": [{"path": str(s.resolve()), "platform": p, "fingerprint": fingerprint(ds)}
                                  for s, p, ds in zip(sources, platforms, datasets)],
                      **({"test_platform": test_platform} if test_platform else {})},
            "platforms": {p: sum(len(ds.all_episodes()) for ds, q in zip(datasets, platforms) if q == p)
                          for p in dict.fromkeys(platforms)}}
    if replace_stale and previous_build(out) not in (None, card["build"]):
        shutil.rmtree(out)  # a source grew since (a new held-out split): cheap to mix again
    plan = []  # (episode, its split in the mix, its name there, platform)
    for ds, platform, tag in zip(datasets, platforms, tags):
        for ep in ds.all_episodes():
            split = ep.split
            if platform == test_platform:
                if split not in ("train", "valid", "test") or "of_episode" in ep.extra:
                    continue  # a copy of a rollout (another camera) or a held-out task
                split = PLATFORM_SPLIT
            plan.append((ep, split, f"{tag}-{ep.id}", platform, tag))
    with resumable_build(out, card, "holds a mix of other datasets (or of their earlier contents); use another "
                         "--out folder", link=link) as writer:
        for ep, split, name, platform, tag in tqdm(plan, desc="mix", unit="episode", disable=None if progress else True):
            if writer.has(name):
                continue
            extra = {**ep.extra, "platform": platform, "mixed_from": ep.id}
            if "of_episode" in extra:  # a held-out copy names its episode, renamed alike
                extra["of_episode"] = f"{tag}-{extra['of_episode']}"
            writer.write(name, split, ep.instruction, ep.before, ep.after, ep.label, extra, ep.frames)
    return out
