"""Narrators: an image and a prompt in, a description out (the Narrative Representation's text).

    n = create_narrator("hf:Salesforce/instructblip-vicuna-7b")   # or a local folder
    n = create_narrator("openai:gpt-4o-mini")                      # any OpenAI-compatible server
    n = create_narrator("gemini:gemini-2.5-flash")
    n.describe("before.jpg", narrative_prompt("open the drawer"))

Three families behind one interface, each registering itself with @register_narrator when
spom.narration imports it (this module imports none of them):
- `hf:<model id or folder>` (hf.py): a local Hugging Face vision-language model via
  `from_pretrained` (InstructBLIP, BLIP-2 or LLaVA, chosen from the config's model_type),
  decoded as in the paper: beam 5, 256 new tokens, repetition penalty 1.5.
- `openai:<model>` (api.py): POST {base}/chat/completions with the image as an `image_url` data
  URL (OpenAI, vLLM, Ollama, LM Studio, ...). Base from `base_url`, else $OPENAI_BASE_URL, else
  https://api.openai.com/v1; key from $OPENAI_API_KEY (or `api_key_env`), required only by
  api.openai.com itself.
- `gemini:<model>` (api.py): POST {base}/v1beta/models/<model>:generateContent with an
  inline_data image part; key from $GEMINI_API_KEY or $GOOGLE_API_KEY (x-goog-api-key header);
  base from `base_url`, else $GEMINI_BASE_URL, else https://generativelanguage.googleapis.com.

A narrator's `id` names family, model and decoding settings (not the server address), so the
narrative cache is keyed by what produced the text. Nothing connects or loads on creation: API
keys are read, and models loaded, on the first real `describe`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

from spom.errors import SpomError

if TYPE_CHECKING:
    from spom.apiclient import RetryPolicy

# The paper's InstructBLIP prompt (docs/paper.md); {instruction} is the episode's instruction.
PAPER_PROMPT = (
    "Give a clear, comprehensive and detailed description of the state of the objects shown in "
    "this image. For each object, mention their colors, sizes, shapes, how they are placed "
    "(upright, etc.), position within the image and relative position to other objects. Begin "
    "with the phrase 'In the image,'. Only use information that can be gained from the image. "
    "Mention the objects that appear in the sentence string below. If the objects in the "
    "sentence string are not present in the image, mention that they are not present. Sentence "
    "string: '{instruction}'."
)


def narrative_prompt(instruction: str, template: str = PAPER_PROMPT) -> str:
    return template.replace("{instruction}", instruction)


class NarrationError(SpomError):
    """This image got no usable description (an empty or malformed reply); others may."""


@dataclass
class Decoding:
    """The paper's settings (docs/paper.md). Its max_length=256 counted generated tokens
    (generation from embeddings in the transformers of its time), hence max_new_tokens here."""
    num_beams: int = 5
    max_new_tokens: int = 256
    repetition_penalty: float = 1.5

    def tag(self) -> str:
        return f"beam{self.num_beams}-new{self.max_new_tokens}-rep{self.repetition_penalty:g}"


class Narrator(ABC):
    id: str  # e.g. "openai:gpt-4o-mini@t0-new256"
    concurrent: bool = False  # API narrators may be called from several threads at once
    spec_form: str  # how a spec of this family reads, e.g. "openai:<model>"

    @classmethod
    @abstractmethod
    def from_spec(cls, spec: str, name: str, base_url: str | None, api_key_env: str | None,
                  policy: RetryPolicy | None, decoding: Decoding | None) -> "Narrator":
        """The narrator for create_narrator(spec, ...), name being what follows "family:"."""

    @abstractmethod
    def describe(self, image, prompt: str) -> str:
        """One description. Raises NarrationError / ApiError (fatal or not) on failure."""

    def to(self, device) -> "Narrator":
        """Where a local model runs (an API narrator has nothing to move)."""
        return self

    def check(self) -> None:
        """Called once before a batch of uncached calls: a missing key is one error, up front.
        Nothing to check by default."""


_FAMILIES: dict[str, type[Narrator]] = {}


def register_narrator(family: str):
    """Class decorator: specs "<family>:<name>" create this narrator class."""
    def deco(cls: type[Narrator]) -> type[Narrator]:
        _FAMILIES[family] = cls
        return cls

    return deco


def create_narrator(spec: str, base_url: str | None = None, api_key_env: str | None = None,
                    policy: RetryPolicy | None = None, decoding: Decoding | None = None,
                    device=None) -> Narrator:
    """spec: "hf:<model id or folder>", "openai:<model>" or "gemini:<model>". decoding: a local
    model's settings (default: the paper's)."""
    family, sep, name = spec.partition(":")
    if not sep or family not in _FAMILIES or not name:
        forms = [cls.spec_form for cls in _FAMILIES.values()]
        expected = ", ".join(forms[:-1]) + " or " + forms[-1] if len(forms) > 1 else "".join(forms)
        raise SpomError(f"narrator {spec!r}: expected {expected}")
    narrator = _FAMILIES[family].from_spec(spec, name, base_url, api_key_env, policy, decoding)
    return narrator.to(device) if device is not None else narrator
