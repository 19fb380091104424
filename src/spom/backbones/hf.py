"""Loading from Hugging Face (`from_pretrained`, the hub), shared by every family that does it:
the text encoders, the HF image families, CLIP ResNet's hub checkpoints and the HF narrator.

transformers is imported inside the functions: importing spom loads none of it. A model that
cannot be loaded (not in the cache with no network, a folder that does not exist, unreadable
files) becomes one SpomError line naming the model and how to provide it.
"""

from __future__ import annotations

from contextlib import contextmanager

from spom.errors import SpomError

# What a failed from_pretrained raises: missing / not cached (OSError), unreadable or unknown
# (ValueError), weights that do not fit the config (RuntimeError).
LOAD_ERRORS = (OSError, ValueError, RuntimeError)


def quiet_transformers() -> None:
    """No progress bars or loading warnings (a random pooler, unused weights) on stderr."""
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def transformers_major() -> int:
    import transformers

    return int(transformers.__version__.split(".")[0])


def not_loaded(what: str, name: str, error: BaseException, alternative: str = "a local folder") -> str:
    """The one line for a model that could not be loaded; alternative: what else the user can give."""
    first = str(error).splitlines()[0] if str(error) else type(error).__name__
    return (f"{what} {name!r} could not be loaded ({first}); with no network, put it in the Hugging "
            f"Face cache (HF_HOME) or give {alternative}")


@contextmanager
def loading(what: str, name: str, alternative: str = "a local folder"):
    """with loading("text model", name): ... from_pretrained(name) ...  → quiet, and a failure
    is the one SpomError line of not_loaded (SpomErrors raised inside pass unchanged)."""
    quiet_transformers()
    try:
        yield
    except LOAD_ERRORS as e:
        raise SpomError(not_loaded(what, name, e, alternative)) from None
