"""spom: success prediction for open-vocabulary manipulation.

Nothing is loaded at import time; `spom.load(checkpoint)` builds a predictor on demand.
"""

__version__ = "0.1.0"


def load(checkpoint, device: str = "cpu"):
    """Load a checkpoint (a run folder or its checkpoint file) as a ready `Predictor`."""
    from spom.predict import Predictor

    return Predictor.load(checkpoint, device=device)


__all__ = ["load", "__version__"]
