"""Narration: a vision-language model (local or behind an API) describes each image; the
descriptions feed the Narrative Representation and are cached on disk (cache.py).

Importing the package registers the narrator families (hf.py, api.py) with narrator.py's
registry; creating a narrator loads nothing and connects nowhere.
"""

# The families register in this order, the order in which a bad spec's message lists them.
from spom.narration import hf  # noqa: F401, I001  (register)
from spom.narration import api  # noqa: F401, I001  (register)
from spom.narration.narrator import PAPER_PROMPT, Decoding, NarrationError, Narrator, create_narrator, narrative_prompt

__all__ = ["PAPER_PROMPT", "Decoding", "NarrationError", "Narrator", "create_narrator", "narrative_prompt"]
