"""A trained model ready for robot code: `spom.load(ckpt).predict(instruction, before, after)`."""

from __future__ import annotations

import numpy as np
import torch

from spom.checkpoint import load_checkpoint
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.features.table import Encoders, build_features, episode_features
from spom.train import predict_logits, probs_from_logits


class Predictor:
    def __init__(self, model, preset, config: dict):
        self.model = model
        self.preset = preset
        self.config = config
        self.threshold = float(config.get("threshold", 0.5))
        self.temperature = float(config.get("temperature", 1.0))
        # Fine-tuned backbones run inside the model (on pixels), with the checkpoint's weights.
        self.encoders = Encoders(preset.representation, preset.train.unfreeze)
        self.encoders.shapes = {s: tuple(v) for s, v in config.get("image_shapes", {}).items()}

    @classmethod
    def load(cls, path, device: str = "cpu") -> "Predictor":
        if device != "cpu":
            raise SpomError(f"device {device!r}: this build of spom runs on the CPU only")
        model, preset, config = load_checkpoint(path)
        pred = cls(model, preset, config)
        pred._check_backbones(path)
        return pred

    def _check_backbones(self, path) -> None:
        # The same weights *and* preprocessing as in training, or the features mean something else.
        have, want = self.encoders.ids(), self.config.get("backbones", {})
        for name, bid in want.items():
            if have.get(name) != bid:
                raise SpomError(f"{path}: checkpoint was trained with backbone {bid!r}; "
                                f"this installation gives {have.get(name)!r}")

    @property
    def representations(self) -> dict:
        return self.config["representations"]

    def _probs(self, table) -> np.ndarray:
        return probs_from_logits(predict_logits(self.model, table), self.temperature)

    def predict_many(self, instructions: list[str], befores: list, afters: list,
                     narratives: list[tuple[str, str]] | None = None,
                     cache: FeatureCache | None = None, progress: bool = False) -> np.ndarray:
        with torch.inference_mode():
            table = build_features(self.encoders, instructions, befores, afters, None, narratives,
                                   cache, progress)
            return self._probs(table)

    def predict(self, instruction: str, before, after, narrative_before: str | None = None,
                narrative_after: str | None = None) -> float:
        """P(success). before/after: image paths, PIL images or numpy arrays (any size, RGB,
        grayscale or RGBA)."""
        narratives = [(narrative_before, narrative_after)] if self.preset.representation.nr else None
        return float(self.predict_many([instruction], [before], [after], narratives)[0])

    def predict_episodes(self, episodes, cache: FeatureCache | None = None, progress: bool = True) -> np.ndarray:
        with torch.inference_mode():
            return self._probs(episode_features(self.encoders, episodes, cache, progress))
