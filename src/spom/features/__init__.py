"""Frozen features: computed once in batches, cached on disk by content hash + backbone id."""
