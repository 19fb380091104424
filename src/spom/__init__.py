"""spom: success prediction for open-vocabulary manipulation.

Nothing is loaded at import time; `spom.load(checkpoint)` builds a predictor on demand.
"""

from spom.version import __version__


def load(checkpoint, device: str = "auto", precision: str = "fp32"):
    """A ready `Predictor` from a checkpoint folder, a file in it, a run folder holding
    `checkpoint/`, or a Hugging Face Hub repo id ("user/repo", through the hub cache), on
    `device` (auto = CUDA, else MPS, else CPU; cpu, cuda, cuda:N, mps) at `precision` (fp32,
    bf16, fp16)."""
    from spom.predict import Predictor

    return Predictor.load(checkpoint, device, precision)


__all__ = ["load", "__version__"]
