"""Formerly the backbones and narrators; these now live in spom.backbones and spom.narration."""
