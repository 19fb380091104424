"""The λ-representation: its slots (config), token layout, backbone pool and assembly."""

from spom.representation.config import SLOTS, RepresentationConfig, split_source
from spom.representation.layout import Slot, TokenLayout

__all__ = ["SLOTS", "RepresentationConfig", "Slot", "TokenLayout", "split_source"]
