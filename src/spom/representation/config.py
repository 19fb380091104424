"""Which backbone outputs fill the λ-representation's slots, and the instruction's tokens.

A source is "<backbone>:<output>", e.g. "efficientnet-lite0:grid". Each image becomes the token
sequence [SR sources…, AR sources…, NR sources…] (the order of layout.py); NR sources embed the
image's narrative text (episode fields `narrative_before` / `narrative_after`), so they are used
only when a dataset carries narratives or a `narrator` is configured (docs/paper.md).

`narrator` (e.g. "hf:Salesforce/instructblip-vicuna-7b", "openai:gpt-4o", see spom.narration)
describes every image at train and predict time, through the narrative cache; without one,
narratives come from the dataset (`spom narrate` writes them) and, at predict time, from the
caller. An image whose narration failed has "narrative missing": its NR features are zero.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from spom.errors import require

SLOTS = ("sr", "ar", "nr")


def split_source(source: str) -> tuple[str, str]:
    """"hf-vit:/models/vit:cls" → ("hf-vit:/models/vit", "cls")."""
    backbone, _, output = source.rpartition(":")
    return backbone, output


def is_source(value) -> bool:
    if not isinstance(value, str):
        return False
    backbone, output = split_source(value)
    return bool(backbone) and bool(output)


@dataclass
class RepresentationConfig:
    sr: list[str] = field(default_factory=lambda: ["efficientnet-lite0-stage3:pooled", "efficientnet-lite0-stage3:grid"])
    ar: list[str] = field(default_factory=list)  # no CLIP-like weights ship on PyPI (docs/backbones.md)
    nr: list[str] = field(default_factory=lambda: ["minilm-l6:pooled"])
    language: list[str] = field(default_factory=lambda: ["minilm-l6:tokens", "minilm-l6:pooled"])
    # k×k average pooling of grid sources (stage 3's 28×28 → 2×2 at k=14; a 14×14 grid at k=7):
    # the decoder's cost grows with tokens squared, and 5 tokens an image rank as well as 50 (7×7)
    # on every held-out split at 0.3× the training step (README "A coarser grid").
    grid_pool: int = 14
    narrator: str | None = None

    def __post_init__(self):
        for slot in (*SLOTS, "language"):
            sources = getattr(self, slot)
            require(isinstance(sources, list) and all(is_source(s) for s in sources), f"representation.{slot}",
                    'must be a list of "<backbone>:<output>" strings', sources)
            require(len(set(sources)) == len(sources), f"representation.{slot}", "lists a source twice", sources)
        both = sorted(set(self.sr) & set(self.ar))
        require(not both, "representation.ar", "repeats an SR source", both)
        require(isinstance(self.grid_pool, int) and not isinstance(self.grid_pool, bool) and self.grid_pool >= 1,
                "representation.grid_pool", "must be an integer of at least 1", self.grid_pool)
        require(self.narrator is None or (isinstance(self.narrator, str) and self.narrator != ""),
                "representation.narrator", "must be a narrator name", self.narrator)

    def image_sources(self) -> list[str]:
        return self.sr + self.ar

    def image_backbones(self) -> list[str]:
        return _unique(split_source(s)[0] for s in self.image_sources())

    def text_backbones(self) -> list[str]:
        return _unique(split_source(s)[0] for s in self.language + self.nr)

    def without_nr(self) -> "RepresentationConfig":
        return replace(self, nr=[], narrator=None)

    def used(self, fine_tuned=()) -> dict:
        """What a model really used, for predict/eval outputs."""
        used = {"SR": list(self.sr), "AR": list(self.ar), "NR": list(self.nr),
                "language": list(self.language)}
        if self.narrator:
            used["narrator"] = self.narrator
        if fine_tuned:
            used["fine_tuned"] = list(fine_tuned)
        return used

    def to_dict(self) -> dict:
        return asdict(self)


def _unique(xs) -> list[str]:
    return list(dict.fromkeys(xs))
