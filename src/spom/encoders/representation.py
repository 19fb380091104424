"""The λ-representation: which backbone outputs fill the SR / AR / NR slots and the language.

A source is "<backbone>:<output>", e.g. "efficientnet-lite0:grid". Each image becomes the token
sequence [SR sources…, AR sources…, NR sources…]; NR sources embed the image's narrative text
(episode fields `narrative_before` / `narrative_after`), so they are used only when a dataset
carries narratives or a `narrator` is configured. Each source gets its own Linear to the decoder
width (DESIGN.md §1).

`narrator` (e.g. "hf:Salesforce/instructblip-vicuna-7b", "openai:gpt-4o", see
encoders/narrators.py) describes every image at train and predict time, through the narrative
cache; without one, narratives come from the dataset (`spom narrate` writes them) and, at
predict time, from the caller. An image whose narration failed has "narrative missing": its NR
features are zero (features/table.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

SLOTS = ("sr", "ar", "nr")


@dataclass
class RepresentationConfig:
    sr: list[str] = field(default_factory=lambda: ["efficientnet-lite0:pooled", "efficientnet-lite0:grid"])
    ar: list[str] = field(default_factory=list)  # no CLIP-like weights ship on PyPI
    nr: list[str] = field(default_factory=lambda: ["minilm-l6:pooled"])
    language: list[str] = field(default_factory=lambda: ["minilm-l6:tokens", "minilm-l6:pooled"])
    # k×k average pooling of grid sources (14×14 → 7×7 at k=2): the decoder's cost grows with
    # tokens squared, and 2 CPU cores cannot afford 196 grid tokens per image.
    grid_pool: int = 2
    narrator: str | None = None

    def image_sources(self) -> list[str]:
        return self.sr + self.ar

    def image_backbones(self) -> list[str]:
        return _unique(split_source(s)[0] for s in self.image_sources())

    def text_backbones(self) -> list[str]:
        return _unique(split_source(s)[0] for s in self.language + self.nr)

    def without_nr(self) -> "RepresentationConfig":
        return replace(self, nr=[], narrator=None)

    def used(self) -> dict:
        """What a model really used, for predict/eval outputs."""
        used = {"SR": list(self.sr), "AR": list(self.ar), "NR": list(self.nr),
                "language": list(self.language)}
        if self.narrator:
            used["narrator"] = self.narrator
        return used

    def to_dict(self) -> dict:
        return asdict(self)


def _unique(xs) -> list[str]:
    return list(dict.fromkeys(xs))


def split_source(source: str) -> tuple[str, str]:
    backbone, _, output = source.rpartition(":")
    return backbone, output
