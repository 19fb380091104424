"""spom: success prediction for open-vocabulary manipulation.

Nothing is loaded at import time; `spom.load(checkpoint)` builds a predictor on demand.
"""

from spom.version import __version__


def load(checkpoint):
    """A ready `Predictor` from a checkpoint folder, a file in it, a run folder holding
    `checkpoint/`, or a Hugging Face Hub repo id ("user/repo", through the hub cache)."""
    from spom.predict import Predictor

    return Predictor.load(checkpoint)


__all__ = ["load", "__version__"]
