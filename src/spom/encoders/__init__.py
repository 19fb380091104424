"""Frozen backbones behind one interface (a timm-like registry), and the λ-representation slots."""

from spom.encoders.registry import Backbone, available_backbones, create_backbone

__all__ = ["Backbone", "available_backbones", "create_backbone"]
