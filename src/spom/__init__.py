"""spom: success prediction for open-vocabulary manipulation.

Nothing is loaded at import time; `spom.load(checkpoint)` builds a predictor on demand.
"""

from spom.version import __version__


def load(checkpoint, device: str = "auto", precision: str = "fp32", operating_point: str = "default"):
    """A ready `Predictor` from a checkpoint folder, a file in it, a run folder holding
    `checkpoint/`, or a Hugging Face Hub repo id ("user/repo", through the hub cache), on
    `device` (auto = CUDA, else MPS, else CPU; cpu, cuda, cuda:N, mps) at `precision` (fp32,
    bf16, fp16), deciding at `operating_point` (default = P >= 0.5, accuracy, precision:X,
    recall:X, conformal:A, threshold:T; chosen on the checkpoint's validation scores)."""
    from spom.predict import Predictor

    return Predictor.load(checkpoint, device, precision, operating_point)


__all__ = ["load", "__version__"]
