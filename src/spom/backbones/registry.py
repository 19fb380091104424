"""One interface for every frozen backbone: images or texts in, named token tensors out.

    from spom.backbones import create_backbone
    bb = create_backbone("efficientnet-lite0")
    bb.encode([rgb, rgb])  # {"pooled": (2, 1, 1280), "grid": (2, 196, 112)}

A backbone's `id` names the weights and the preprocessing, so cached features are keyed by it.
Names are registered with @register; families that take an argument register a prefix with
@register_prefix, e.g. "hf-text:<model id or folder>" loads any Hugging Face BERT-family /
sentence-transformers encoder through `from_pretrained`.

This module imports no family: each family module registers itself when imported, and the
package `spom.backbones` imports them all (as timm does), so callers import from the package.

A backbone created within `named_by_checkpoint(...)` was named by a checkpoint, i.e. by whoever
made it, not by the user: its family loads only data from the files it names, never code
(clip_resnet: TorchScript).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Callable

import torch

from spom.errors import SpomError


class Backbone(ABC):
    id: str  # weights + preprocessing, e.g. "efficientnet-lite0/imagenet@224-bilinear-m127s128"
    kind: str  # "image" or "text"
    # output name → (tokens, dim); text outputs with tokens > 1 come with a "<name>_mask".
    outputs: dict[str, tuple[int, int]]

    trainable: bool = False  # see TrainableImageBackbone
    device: torch.device = torch.device("cpu")  # where the weights are and the inputs go

    def to(self, device) -> "Backbone":
        """Move the weights (the `net`, or a two-tower `model`) to device; encode then runs there."""
        self.device = torch.device(device)
        for attr in ("net", "model"):
            module = getattr(self, attr, None)
            if isinstance(module, torch.nn.Module):
                module.to(self.device)
        return self

    @abstractmethod
    def encode(self, batch: list) -> dict[str, torch.Tensor]:
        """A batch of RGB uint8 arrays (image backbones) or strings (text backbones) → outputs,
        computed without gradients."""

    # encode in two halves, so that feature extraction can prepare the next batch (on the CPU,
    # in another thread) while this one runs: encode(batch) == run(prepare(batch)).
    def prepare(self, batch: list):
        return batch

    def run(self, prepared) -> dict[str, torch.Tensor]:
        return self.encode(prepared)


class TrainableImageBackbone(Backbone):
    """An image backbone that can also be fine-tuned end to end (inside the model,
    model/repformer.py): `net` holds the weights, `preprocess` is fixed (so computed once) and
    `forward_batch` is differentiable; encode is the two without gradients."""

    kind = "image"
    trainable = True
    net: torch.nn.Module

    @abstractmethod
    def preprocess(self, batch: list) -> torch.Tensor:
        """RGB uint8 arrays → the pixel tensor forward_batch takes."""

    @abstractmethod
    def forward_batch(self, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        """Differentiable outputs of a preprocessed batch."""

    def prepare(self, batch: list) -> torch.Tensor:
        return self.preprocess(batch)

    @torch.no_grad()
    def run(self, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.forward_batch(pixels.to(self.device))

    def encode(self, batch: list) -> dict[str, torch.Tensor]:
        return self.run(self.prepare(batch))


_REGISTRY: dict[str, Callable[[], Backbone]] = {}
_PREFIXES: dict[str, Callable[[str], Backbone]] = {}  # "prefix" → factory(argument after "prefix:")


def register(name: str):
    def deco(factory):
        _REGISTRY[name] = factory
        return factory

    return deco


def register_prefix(prefix: str):
    def deco(factory):
        _PREFIXES[prefix] = factory
        return factory

    return deco


def available_backbones() -> list[str]:
    return sorted(_REGISTRY) + [f"{p}:<model id or folder>" for p in sorted(_PREFIXES)]


def create_backbone(name: str) -> Backbone:
    """Nothing is loaded until here: the factory reads the weights."""
    prefix, sep, arg = name.partition(":")
    if sep and prefix in _PREFIXES:
        if not arg:
            raise SpomError(f"backbone {name!r}: give a model id or folder after {prefix + ':'!r}")
        return _PREFIXES[prefix](arg)
    if name not in _REGISTRY:
        raise SpomError(f"unknown backbone {name!r} (available: {', '.join(available_backbones())})")
    return _REGISTRY[name]()


_NAMED_BY: ContextVar[str | None] = ContextVar("spom_backbones_named_by", default=None)


@contextmanager
def named_by_checkpoint(checkpoint):
    """Backbones created within are named by `checkpoint` (a folder or repo id; None: by the user)."""
    token = _NAMED_BY.set(None if checkpoint is None else str(checkpoint))
    try:
        yield
    finally:
        _NAMED_BY.reset(token)


def naming_checkpoint() -> str | None:
    """The checkpoint that named the backbone being created, or None when the user did."""
    return _NAMED_BY.get()
