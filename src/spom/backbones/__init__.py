"""Frozen backbones behind one interface (a timm-like registry).

Importing the package imports every family module, and each registers its names with
`spom.backbones.registry`; no weights are loaded (and no connection opened) until
`create_backbone`.
"""

from spom.backbones import clip_resnet, efficientnet, embedding_api, hf_vision, text  # noqa: F401  (register)
from spom.backbones.registry import Backbone, TrainableImageBackbone, available_backbones, create_backbone

__all__ = ["Backbone", "TrainableImageBackbone", "available_backbones", "create_backbone"]
