"""The API narrators, `openai:<model>` (any OpenAI-compatible chat server) and `gemini:<model>`,
on one base: model, server, key and retry policy; the HTTP calls go through spom.apiclient.
Wire formats and where base URLs and keys come from: narrator.py."""

from __future__ import annotations

import base64
import io
import os
from abc import abstractmethod
from pathlib import Path

from spom.apiclient import RetryPolicy, api_base, api_key, post_json
from spom.errors import SpomError
from spom.narration.narrator import NarrationError, Narrator, register_narrator


def image_payload(image) -> tuple[str, bytes]:
    """(mime type, bytes): JPEG / PNG files as they are, anything else re-encoded as PNG."""
    if isinstance(image, (str, Path)):
        suffix = Path(image).suffix.lower()
        mime = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}.get(suffix)
        if mime:
            from spom.data.images import check_image_file

            check_image_file(Path(image))  # a regular file under the size cap: never /dev/zero or a FIFO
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

    @classmethod
    def from_spec(cls, spec, name, base_url, api_key_env, policy, decoding):
        return cls(name, base_url=base_url, api_key_env=api_key_env, policy=policy)

    @abstractmethod
    def _base(self, base_url: str | None) -> str:
        """The API base URL: base_url, else the family's environment variable, else its default."""

    @abstractmethod
    def _auth(self, key: str) -> dict[str, str]:
        """The request header that carries the API key."""

    def _key(self) -> str | None:
        # Local servers (vLLM, Ollama, LM Studio) take no key; the vendor's own server does.
        return api_key(self.key_env, self.base == self.DEFAULT_BASE, f"narrator {self.id}")

    def check(self) -> None:
        self._key()

    def _post(self, url: str, body: dict):
        key = self._key()
        return post_json(url, body, self._auth(key) if key else {}, self.policy, what=f"narrator {self.id}")


@register_narrator("openai")
class OpenAIChatNarrator(_ApiNarrator):
    scheme, spec_form = "openai", "openai:<model>"
    DEFAULT_BASE = "https://api.openai.com/v1"
    KEY_ENVS = ("OPENAI_API_KEY",)

    def _base(self, base_url):
        return api_base(base_url or os.environ.get("OPENAI_BASE_URL") or self.DEFAULT_BASE)

    def _auth(self, key):
        return {"Authorization": f"Bearer {key}"}

    def describe(self, image, prompt: str) -> str:
        mime, data = image_payload(image)
        url = f"data:{mime};base64,{base64.b64encode(data).decode()}"
        body = {"model": self.model, "temperature": 0, "max_tokens": self.max_tokens,
                "messages": [{"role": "user", "content": [
                    {"type": "text", "text": prompt},
                    {"type": "image_url", "image_url": {"url": url}}]}]}
        reply = self._post(f"{self.base}/chat/completions", body)
        try:
            message = reply["choices"][0]["message"]
            content = message.get("content")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise NarrationError("malformed reply: no choices[0].message") from None
        if not content and message.get("refusal"):
            raise NarrationError(f"the model refused: {message['refusal']}")
        return _reply_text(content, "choices[0].message.content")


@register_narrator("gemini")
class GeminiNarrator(_ApiNarrator):
    scheme, spec_form = "gemini", "gemini:<model>"
    DEFAULT_BASE = "https://generativelanguage.googleapis.com"
    KEY_ENVS = ("GEMINI_API_KEY", "GOOGLE_API_KEY")

    def _base(self, base_url):
        base = (base_url or os.environ.get("GEMINI_BASE_URL") or self.DEFAULT_BASE).rstrip("/")
        return base.removesuffix("/v1beta")  # the API version is part of the path below

    def _auth(self, key):
        return {"x-goog-api-key": key}

    def describe(self, image, prompt: str) -> str:
        mime, data = image_payload(image)
        body = {"contents": [{"role": "user", "parts": [
                    {"text": prompt},
                    {"inline_data": {"mime_type": mime, "data": base64.b64encode(data).decode()}}]}],
                "generationConfig": {"temperature": 0, "maxOutputTokens": self.max_tokens}}
        reply = self._post(f"{self.base}/v1beta/models/{self.model}:generateContent", body)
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
