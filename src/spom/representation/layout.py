"""The token layout: where each source's tokens sit in the decoder's input, and under which key.

One image's λ-representation is the concatenation, in this order, of

    [SR sources…, AR sources…, NR sources…]       each source: tokens × dim, own Linear to d_model

and the instruction's is [language sources…]. A `Slot` names one source's slot ("sr", "ar",
"nr" or "language"), its key in the feature dicts and its shape; its position is its place in
the layout's list (the decoder concatenates the slots in that order). The layout is built once from the features (assemble.py), used by training,
prediction and fine-tuning alike, and stored in every checkpoint, so a checkpoint alone says
what the model reads.

Keys: an image or language source is keyed by itself ("efficientnet-lite0:grid"); an NR source
by "nr:<source>" (the same text backbone may also encode the instruction). An image backbone
that is fine-tuned runs inside the model on preprocessed pixels, fed under "pixels:<backbone>".
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F

from spom.errors import SpomError, require
from spom.representation.config import RepresentationConfig, is_source, split_source

IMAGE_SLOTS = ("sr", "ar", "nr")


def slot_key(slot: str, source: str) -> str:
    return f"nr:{source}" if slot == "nr" else source


def pixel_key(backbone: str) -> str:
    return f"pixels:{backbone}"


@dataclass(frozen=True)
class Slot:
    slot: str  # "sr", "ar", "nr" or "language"
    source: str  # "<backbone>:<output>"
    tokens: int
    dim: int

    def __post_init__(self):
        # A layout is read back from a checkpoint's config.json: data from elsewhere.
        require(self.slot in (*IMAGE_SLOTS, "language"), "slot", f"must be one of {', '.join(IMAGE_SLOTS)}, language",
                self.slot)
        require(is_source(self.source), "source", 'must be a "<backbone>:<output>" string', self.source)
        for name in ("tokens", "dim"):
            v = getattr(self, name)
            require(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1, name,
                    "must be an integer of at least 1", v)

    @property
    def key(self) -> str:
        return slot_key(self.slot, self.source)

    @property
    def backbone(self) -> str:
        return split_source(self.source)[0]

    @property
    def output(self) -> str:
        return split_source(self.source)[1]


@dataclass
class TokenLayout:
    image: list[Slot]  # one image's token sequence, in order
    text: list[Slot]  # the instruction's
    grid_pool: int = 1  # k×k pooling of grid outputs (applied to fine-tuned backbones' outputs too)
    fine_tuned: list[str] = field(default_factory=list)  # image backbones run inside the model

    @staticmethod
    def build(rep: RepresentationConfig, shape_of, fine_tuned=()) -> "TokenLayout":
        """shape_of(slot, source) → (tokens, dim) as the features have them."""
        image = [Slot(slot, s, *shape_of(slot, s)) for slot in IMAGE_SLOTS for s in getattr(rep, slot)]
        text = [Slot("language", s, *shape_of("language", s)) for s in rep.language]
        return TokenLayout(image, text, rep.grid_pool, list(fine_tuned))

    def image_shapes(self) -> dict[str, tuple[int, int]]:
        return {s.key: (s.tokens, s.dim) for s in self.image}

    def text_shapes(self) -> dict[str, tuple[int, int]]:
        return {s.key: (s.tokens, s.dim) for s in self.text}

    def tuned_slots(self, backbone: str) -> list[Slot]:
        return [s for s in self.image if s.slot != "nr" and s.backbone == backbone]

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TokenLayout":
        """A layout as a checkpoint's config.json stores it; SpomError "token layout: ..." naming
        the field when it is malformed."""
        def slots(part: str, kinds: tuple) -> list[Slot]:
            out = []
            for i, s in enumerate(d[part]):
                try:
                    slot = Slot(**s)
                except SpomError as e:
                    raise SpomError(f"token layout: {part}[{i}]: {e}") from None
                require(slot.slot in kinds, f"layout.{part}[{i}].slot", f"must be one of {', '.join(kinds)}",
                        slot.slot)
                out.append(slot)
            return out

        try:
            image, text = slots("image", IMAGE_SLOTS), slots("text", ("language",))
            grid_pool, fine_tuned = d.get("grid_pool", 1), d.get("fine_tuned", [])
        except (KeyError, TypeError, AttributeError) as e:
            raise SpomError(f"token layout: malformed ({e})") from None
        require(isinstance(grid_pool, int) and not isinstance(grid_pool, bool) and grid_pool >= 1,
                "layout.grid_pool", "must be an integer of at least 1", grid_pool)
        require(isinstance(fine_tuned, list) and all(isinstance(n, str) and n for n in fine_tuned),
                "layout.fine_tuned", "must be a list of backbone names", fine_tuned)
        return TokenLayout(image, text, grid_pool, list(fine_tuned))

    @staticmethod
    def from_shapes(image_shapes: dict, text_shapes: dict, rep: RepresentationConfig | None = None,
                    fine_tuned=()) -> "TokenLayout":
        """The layout of a format-1 checkpoint, which stored only the shapes, in token order
        (keys of rep.ar are AR, "nr:" keys NR, the others SR)."""
        rep = rep or RepresentationConfig(ar=[], grid_pool=1)
        ar = set(rep.ar)

        def slot_of(key):
            return ("nr", key[3:]) if key.startswith("nr:") else ("ar" if key in ar else "sr", key)

        try:
            image = [Slot(*slot_of(k), int(t), int(d)) for k, (t, d) in image_shapes.items()]
            text = [Slot("language", k, int(t), int(d)) for k, (t, d) in text_shapes.items()]
        except (AttributeError, TypeError, ValueError, OverflowError) as e:  # not {key: [tokens, dim]}
            raise SpomError(f"token layout: malformed image_shapes / text_shapes ({e})") from None
        return TokenLayout(image, text, rep.grid_pool, list(fine_tuned))


def pooled_tokens(tokens: int, output: str, k: int) -> int:
    """Tokens of an output after the layout's grid pooling (ceil mode, as pool_grid)."""
    return math.ceil(math.isqrt(tokens) / k) ** 2 if output == "grid" and k > 1 else tokens


def pool_grid(x: torch.Tensor, k: int) -> torch.Tensor:
    """N×(s·s)×D grid tokens → N×(⌈s/k⌉²)×D by k×k average pooling."""
    if k <= 1:
        return x
    n, t, d = x.shape
    side = int(round(t ** 0.5))
    g = x.transpose(1, 2).reshape(n, d, side, side)
    return F.avg_pool2d(g, k, ceil_mode=True).flatten(2).transpose(1, 2).contiguous()


def slot_tensor(outputs: dict, output: str, grid_pool: int) -> torch.Tensor:
    """One source's tokens from its backbone's outputs (cached or live): grids pooled k×k."""
    t = outputs[output]
    return pool_grid(t, grid_pool) if output == "grid" else t
