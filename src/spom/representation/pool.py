"""The backbones one representation needs, created on first use and kept for the whole run."""

from __future__ import annotations

from spom.backbones import Backbone, create_backbone
from spom.device import check_precision, resolve_device
from spom.errors import SpomError
from spom.representation.config import RepresentationConfig
from spom.representation.layout import TokenLayout


class BackbonePool:
    """rep's backbones and narrator, on `device` at `precision`. Image backbones in `fine_tuned`
    are trained with the decoder: their images stay pixels, never cached features. `layout` (a
    checkpoint's) gives the size of an NR source when no narrative of a batch could be embedded."""

    def __init__(self, rep: RepresentationConfig, fine_tuned=(), layout: TokenLayout | None = None,
                 device="cpu", precision: str = "fp32"):
        self.rep = rep
        self.fine_tuned = list(fine_tuned)
        self.layout = layout
        self.device = resolve_device(device)
        self.precision = check_precision(precision)
        self._made: dict[str, Backbone] = {}
        self._narrator = None

    def get(self, name: str) -> Backbone:
        if name not in self._made:
            self._made[name] = create_backbone(name).to(self.device)
        return self._made[name]

    def narrator(self):
        if self._narrator is None:
            from spom.narration import create_narrator

            self._narrator = create_narrator(self.rep.narrator, device=self.device)
        return self._narrator

    def ids(self) -> dict[str, str]:
        """backbone name → id (weights + preprocessing): a checkpoint records them."""
        return {n: self.get(n).id for n in self.rep.image_backbones() + self.rep.text_backbones()}

    def check_fine_tunable(self) -> None:
        """One-line error unless every fine-tuned name is a trainable image backbone of rep."""
        image = self.rep.image_backbones()
        for name in self.fine_tuned:
            if name not in image:
                raise SpomError(f"--unfreeze {name}: not an image backbone of this representation "
                                f"(its image backbones: {', '.join(image) or 'none'})")
            if not self.get(name).trainable:
                raise SpomError(f"backbone {name!r} cannot be unfrozen: it gives frozen features only "
                                "(no preprocess / forward_batch for training)")
