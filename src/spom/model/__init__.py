"""The Contrastive λ-Representation Decoder and its presets."""
