"""Narrators: an image and a prompt in, a description out (the Narrative Representation's text).

    n = create_narrator("hf:Salesforce/instructblip-vicuna-7b")   # or a local folder
    n = create_narrator("openai:gpt-4o-mini")                      # any OpenAI-compatible server
    n = create_narrator("gemini:gemini-2.5-flash")
    n.describe("before.jpg", narrative_prompt("open the drawer"))

Three families behind one interface:
- `hf:<model id or folder>`: a local Hugging Face vision-language model via `from_pretrained`
  (InstructBLIP, BLIP-2 or LLaVA, chosen from the config's model_type), decoded as in the paper:
  beam 5, 256 new tokens, repetition penalty 1.5.
- `openai:<model>`: POST {base}/chat/completions with the image as an `image_url` data URL
  (OpenAI, vLLM, Ollama, LM Studio, ...). Base from `base_url`, else $OPENAI_BASE_URL, else
  https://api.openai.com/v1; key from $OPENAI_API_KEY (or `api_key_env`), required only by
  api.openai.com itself.
- `gemini:<model>`: POST {base}/v1beta/models/<model>:generateContent with an inline_data image
  part; key from $GEMINI_API_KEY or $GOOGLE_API_KEY (x-goog-api-key header); base from
  `base_url`, else $GEMINI_BASE_URL, else https://generativelanguage.googleapis.com.

A narrator's `id` names family, model and decoding settings (not the server address), so the
narrative cache is keyed by what produced the text. Nothing connects or loads on creation: API
keys are read, and models loaded, on the first real `describe`.
"""

from __future__ import annotations

import base64
import io
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from spom.encoders.http import ApiError, RetryPolicy, api_base, api_key, post_json
from spom.errors import SpomError

# DESIGN.md §1: the paper's InstructBLIP prompt; {instruction} is the episode's instruction.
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
    """The paper's settings. Its max_length=256 counted generated tokens (generation from
    embeddings in the transformers of its time), hence max_new_tokens here."""
    num_beams: int = 5
    max_new_tokens: int = 256
    repetition_penalty: float = 1.5

    def tag(self) -> str:
        return f"beam{self.num_beams}-new{self.max_new_tokens}-rep{self.repetition_penalty:g}"


class Narrator:
    id: str  # e.g. "openai:gpt-4o-mini@t0-new256"
    concurrent: bool = False  # API narrators may be called from several threads at once

    def describe(self, image, prompt: str) -> str:
        """One description. Raises NarrationError / ApiError (fatal or not) on failure."""
        raise NotImplementedError

    def check(self) -> None:
        """Called once before a batch of uncached calls: a missing key is one error, up front."""


def _image_payload(image) -> tuple[str, bytes]:
    """(mime type, bytes): JPEG / PNG files as they are, anything else re-encoded as PNG."""
    if isinstance(image, (str, Path)):
        suffix = Path(image).suffix.lower()
        mime = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}.get(suffix)
        if mime:
            try:
                return mime, Path(image).read_bytes()
            except OSError as e:
                raise SpomError(f"{image}: cannot read image file ({e.strerror})") from None
    from PIL import Image

    from spom.data.images import load_rgb

    buf = io.BytesIO()
    Image.fromarray(load_rgb(image)).save(buf, format="PNG")
    return "image/png", buf.getvalue()


def _reply_text(value, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise NarrationError(f"malformed reply: no text at {where}")
    return value.strip()


class _ApiNarrator(Narrator):
    """A narrator behind an HTTP API: model, server, key, answer length and retry policy."""

    concurrent = True
    scheme: str
    DEFAULT_BASE: str
    KEY_ENVS: tuple[str, ...]

    def __init__(self, model: str, base_url: str | None = None, api_key_env: str | None = None,
                 max_tokens: int = 256, policy: RetryPolicy | None = None):
        self.model = model
        self.base = self._base(base_url)
        self.key_env = (api_key_env,) if api_key_env else self.KEY_ENVS
        self.max_tokens = max_tokens
        self.policy = policy or RetryPolicy()
        # Greedy (temperature 0) for repeatable narratives; beams are not offered by these APIs.
        self.id = f"{self.scheme}:{model}@t0-new{max_tokens}"

    def _base(self, base_url: str | None) -> str:
        raise NotImplementedError

    def _key(self) -> str | None:
        # Local servers (vLLM, Ollama, LM Studio) take no key; the vendor's own server does.
        return api_key(self.key_env, self.base == self.DEFAULT_BASE, f"narrator {self.id}")

    def check(self) -> None:
        self._key()


class OpenAIChatNarrator(_ApiNarrator):
    scheme = "openai"
    DEFAULT_BASE = "https://api.openai.com/v1"
    KEY_ENVS = ("OPENAI_API_KEY",)

    def _base(self, base_url):
        return api_base(base_url or os.environ.get("OPENAI_BASE_URL") or self.DEFAULT_BASE)

    def describe(self, image, prompt: str) -> str:
        mime, data = _image_payload(image)
        url = f"data:{mime};base64,{base64.b64encode(data).decode()}"
        body = {"model": self.model, "temperature": 0, "max_tokens": self.max_tokens,
                "messages": [{"role": "user", "content": [
                    {"type": "text", "text": prompt},
                    {"type": "image_url", "image_url": {"url": url}}]}]}
        key = self._key()
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        reply = post_json(f"{self.base}/chat/completions", body, headers, self.policy,
                          what=f"narrator {self.id}")
        try:
            message = reply["choices"][0]["message"]
            content = message.get("content")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise NarrationError("malformed reply: no choices[0].message") from None
        if not content and message.get("refusal"):
            raise NarrationError(f"the model refused: {message['refusal']}")
        return _reply_text(content, "choices[0].message.content")


class GeminiNarrator(_ApiNarrator):
    scheme = "gemini"
    DEFAULT_BASE = "https://generativelanguage.googleapis.com"
    KEY_ENVS = ("GEMINI_API_KEY", "GOOGLE_API_KEY")

    def _base(self, base_url):
        base = (base_url or os.environ.get("GEMINI_BASE_URL") or self.DEFAULT_BASE).rstrip("/")
        return base.removesuffix("/v1beta")  # the API version is part of the path below

    def describe(self, image, prompt: str) -> str:
        mime, data = _image_payload(image)
        body = {"contents": [{"role": "user", "parts": [
                    {"text": prompt},
                    {"inline_data": {"mime_type": mime, "data": base64.b64encode(data).decode()}}]}],
                "generationConfig": {"temperature": 0, "maxOutputTokens": self.max_tokens}}
        key = self._key()
        headers = {"x-goog-api-key": key} if key else {}
        reply = post_json(f"{self.base}/v1beta/models/{self.model}:generateContent", body, headers,
                          self.policy, what=f"narrator {self.id}")
        if not isinstance(reply, dict):
            raise NarrationError("malformed reply: not a JSON object")
        block = (reply.get("promptFeedback") or {}).get("blockReason")
        if block:
            raise NarrationError(f"prompt blocked ({block})")
        cands = reply.get("candidates")
        cand = cands[0] if isinstance(cands, list) and cands and isinstance(cands[0], dict) else None
        if cand is None:
            raise NarrationError("malformed reply: no candidates")
        parts = (cand.get("content") or {}).get("parts") if isinstance(cand.get("content"), dict) else None
        if not isinstance(parts, list):
            raise NarrationError("malformed reply: no candidates[0].content.parts "
                                 f"(finishReason {cand.get('finishReason')})")
        text = "".join(p.get("text") or "" for p in parts if isinstance(p, dict))
        return _reply_text(text, "candidates[0].content.parts[].text")


_HF_FAMILIES = {  # config.model_type → (model class, processor class)
    "instructblip": ("InstructBlipForConditionalGeneration", "InstructBlipProcessor"),
    "blip-2": ("Blip2ForConditionalGeneration", "Blip2Processor"),
    "llava": ("LlavaForConditionalGeneration", "LlavaProcessor"),
}


class HFNarrator(Narrator):
    """A local vision-language model. Loaded on the first describe (a 7B model takes minutes)."""

    def __init__(self, name_or_path: str, decoding: Decoding | None = None, device: str | None = None):
        self.name = name_or_path
        self.decoding = decoding or Decoding()
        self.device = device
        self.id = f"hf:{name_or_path}@{self.decoding.tag()}"
        self._model = self._processor = None
        self._lock = threading.Lock()

    def _load(self) -> None:
        import torch
        import transformers
        from transformers.utils import logging as hf_logging

        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()
        try:
            cfg = transformers.AutoConfig.from_pretrained(self.name)
        except (OSError, ValueError) as e:
            raise SpomError(f"narrator model {self.name!r} could not be loaded ({str(e).splitlines()[0]}); "
                            "with no network, put it in the Hugging Face cache (HF_HOME) or give a local folder") from None
        if cfg.model_type not in _HF_FAMILIES:
            raise SpomError(f"narrator model {self.name!r}: model type {cfg.model_type!r} is not a supported "
                            f"vision-language family ({', '.join(_HF_FAMILIES)})")
        model_cls, proc_cls = (getattr(transformers, n) for n in _HF_FAMILIES[cfg.model_type])
        self.device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        kwargs = {}
        if self.device.startswith("cuda"):  # half precision: a 7B model fits a 24 GB card
            kwargs["dtype" if int(transformers.__version__.split(".")[0]) >= 5 else "torch_dtype"] = torch.float16
        self._processor = proc_cls.from_pretrained(self.name)
        self._model = model_cls.from_pretrained(self.name, **kwargs).to(self.device).eval()
        self._llava = cfg.model_type == "llava"

    def _text(self, prompt: str) -> str:
        if not self._llava:
            return prompt
        conv = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        if getattr(self._processor, "chat_template", None):
            return self._processor.apply_chat_template(conv, add_generation_prompt=True)
        return f"USER: <image>\n{prompt} ASSISTANT:"  # the llava-1.5 format

    def describe(self, image, prompt: str) -> str:
        import torch
        from PIL import Image

        from spom.data.images import load_rgb

        with self._lock:
            if self._model is None:
                self._load()
        rgb = Image.fromarray(load_rgb(image))
        inputs = self._processor(images=rgb, text=self._text(prompt), return_tensors="pt").to(self.device)
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self._model.dtype)
        d = self.decoding
        with torch.inference_mode():
            out = self._model.generate(**inputs, num_beams=d.num_beams, max_new_tokens=d.max_new_tokens,
                                       repetition_penalty=d.repetition_penalty, do_sample=False)
        ids = inputs["input_ids"]
        if out.shape[1] >= ids.shape[1] and torch.equal(out[0, :ids.shape[1]], ids[0]):
            out = out[:, ids.shape[1]:]  # decoder-only LMs echo the prompt first
        text = self._processor.batch_decode(out, skip_special_tokens=True)[0]
        if not text.strip():
            raise NarrationError("the model generated no text")
        return text.strip()


NARRATOR_FAMILIES = ("hf", "openai", "gemini")


def create_narrator(spec: str, base_url: str | None = None, api_key_env: str | None = None,
                    policy: RetryPolicy | None = None, decoding: Decoding | None = None) -> Narrator:
    """spec: "hf:<model id or folder>", "openai:<model>" or "gemini:<model>". decoding: a local
    model's settings (default: the paper's)."""
    family, sep, name = spec.partition(":")
    if not sep or family not in NARRATOR_FAMILIES or not name:
        raise SpomError(f"narrator {spec!r}: expected hf:<model id or folder>, openai:<model> or gemini:<model>")
    if family == "hf":
        if base_url:
            raise SpomError(f"narrator {spec!r}: --base-url is for API narrators (openai:, gemini:)")
        return HFNarrator(name, decoding)
    cls = OpenAIChatNarrator if family == "openai" else GeminiNarrator
    return cls(name, base_url=base_url, api_key_env=api_key_env, policy=policy)

