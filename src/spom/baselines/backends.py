"""The judges' backends, over the narrator families (spom.narration): a conversation of turns in,
the answer text (with its token log-probabilities where the API gives them) out.

- `openai:<model>`: POST {base}/chat/completions, every image an `image_url` data URL, a
  few-shot example's answer an assistant message; `logprobs: true, top_logprobs: 5`.
- `gemini:<model>`: POST {base}/v1beta/models/<model>:generateContent, user and model turns,
  images as inline_data; `responseLogprobs: true, logprobs: 5` (the answer's
  candidates[0].logprobsResult: chosenCandidates and topCandidates per decoding step).
- `hf:<model id or folder>`: a local vision-language model through the narrator's loader
  (InstructBLIP, BLIP-2, LLaVA): one user turn with one image, greedy, 32 new tokens; no
  log-probabilities.

Server, key and retry policy are the narrators' (`--base-url`, $OPENAI_BASE_URL /
$GEMINI_BASE_URL, $OPENAI_API_KEY / $GEMINI_API_KEY / $GOOGLE_API_KEY, spom.apiclient). A
server that rejects log-probabilities (HTTP 400 naming them) is asked again without, once
told for the run. Nothing connects on creation.
"""

from __future__ import annotations

import base64
import threading
from dataclasses import dataclass

from spom.apiclient import ApiError, RetryPolicy, api_key, post_json
from spom.baselines.conversation import SideBySide, Turn
from spom.errors import SpomError
from spom.narration.api import GeminiNarrator, OpenAIChatNarrator
from spom.narration.api import image_payload  # the narrators' image encoding
from spom.narration.narrator import NarrationError
from spom.runlog import log

TOP_LOGPROBS = 5
MAX_TOKENS = 256  # room for a sentence of prose, or a thinking model's preamble; answers stop early


@dataclass
class Reply:
    text: str  # as the model wrote it (token offsets index into it)
    refused: bool = False  # the API flagged a refusal or blocked the answer; text says why
    logprobs: list | None = None  # per token: [token, logprob, [[alternative, logprob], ...]]


def _payload(part) -> tuple[str, bytes]:
    return image_payload(part.render() if isinstance(part, SideBySide) else part)


class _ApiJudge:
    """What the API judges add to their narrator: a multi-turn request, log-probabilities, and
    messages that say "judge"."""

    HINT: str
    one_image = False

    def _init_judge(self, spec: str, logprobs: bool) -> None:
        self.spec = spec
        self.logprobs = logprobs
        self._logprobs_refused = False
        self._lock = threading.Lock()
        self.id = f"{self.id}{'-logprobs' if logprobs else ''}"

    def _key(self) -> str | None:
        try:
            return api_key(self.key_env, self.base == self.DEFAULT_BASE, f"judge {self.spec}")
        except SpomError as e:
            raise SpomError(f"{e}{self.HINT}") from None

    def _post(self, url: str, body: dict):
        key = self._key()
        return post_json(url, body, self._auth(key) if key else {}, self.policy, what=f"judge {self.spec}")

    def _ask_logprobs(self) -> bool:
        return self.logprobs and not self._logprobs_refused

    def _post_maybe_logprobs(self, url: str, body: dict, without: dict):
        """body asks for log-probabilities; `without` does not. A server that rejects them is
        asked without, for the rest of the run."""
        if not self._ask_logprobs():
            return self._post(url, without)
        try:
            return self._post(url, body)
        except ApiError as e:
            if e.fatal or "logprob" not in str(e).lower():
                raise
            with self._lock:
                if not self._logprobs_refused:
                    self._logprobs_refused = True
                    log.warning(f"warning: {self.spec} does not return log-probabilities ({e}); "
                                "AUROC and ECE come from its hard answers")
            return self._post(url, without)


class OpenAIJudge(_ApiJudge, OpenAIChatNarrator):
    family = "openai"
    HINT = ", or --base-url / $OPENAI_BASE_URL for another OpenAI-compatible server"

    def __init__(self, spec, model, base_url=None, api_key_env=None, policy=None, logprobs=True):
        OpenAIChatNarrator.__init__(self, model, base_url, api_key_env, MAX_TOKENS, policy)
        self._init_judge(spec, logprobs)

    def ask(self, turns: list[Turn]) -> Reply:
        messages = []
        for t in turns:
            if t.role == "model":
                messages.append({"role": "assistant", "content": "".join(t.parts)})
                continue
            content = []
            for p in t.parts:
                if isinstance(p, str):
                    content.append({"type": "text", "text": p})
                else:
                    mime, data = _payload(p)
                    content.append({"type": "image_url",
                                    "image_url": {"url": f"data:{mime};base64,{base64.b64encode(data).decode()}"}})
            messages.append({"role": "user", "content": content})
        plain = {"model": self.model, "temperature": 0, "max_tokens": self.max_tokens, "messages": messages}
        reply = self._post_maybe_logprobs(f"{self.base}/chat/completions",
                                          {**plain, "logprobs": True, "top_logprobs": TOP_LOGPROBS}, plain)
        try:
            choice = reply["choices"][0]
            message = choice["message"]
            content = message.get("content")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise NarrationError("malformed reply: no choices[0].message") from None
        if not content and message.get("refusal"):
            return Reply(str(message["refusal"]), refused=True)
        if not isinstance(content, str):
            raise NarrationError("malformed reply: no text at choices[0].message.content")
        return Reply(content, logprobs=_openai_logprobs(choice.get("logprobs")))


def _openai_logprobs(lp) -> list | None:
    tokens = lp.get("content") if isinstance(lp, dict) else None
    if not isinstance(tokens, list) or not tokens:
        return None
    try:
        return [[t["token"], float(t["logprob"]),
                 [[a["token"], float(a["logprob"])] for a in t.get("top_logprobs") or []]] for t in tokens]
    except (KeyError, TypeError, ValueError):
        return None  # a server's odd shape: the hard answer still counts


class GeminiJudge(_ApiJudge, GeminiNarrator):
    family = "gemini"
    HINT = ""

    def __init__(self, spec, model, base_url=None, api_key_env=None, policy=None, logprobs=True):
        GeminiNarrator.__init__(self, model, base_url, api_key_env, MAX_TOKENS, policy)
        self._init_judge(spec, logprobs)

    def ask(self, turns: list[Turn]) -> Reply:
        contents = []
        for t in turns:
            parts = []
            for p in t.parts:
                if isinstance(p, str):
                    parts.append({"text": p})
                else:
                    mime, data = _payload(p)
                    parts.append({"inline_data": {"mime_type": mime, "data": base64.b64encode(data).decode()}})
            contents.append({"role": t.role, "parts": parts})
        config = {"temperature": 0, "maxOutputTokens": self.max_tokens}
        url = f"{self.base}/v1beta/models/{self.model}:generateContent"
        reply = self._post_maybe_logprobs(
            url, {"contents": contents, "generationConfig": {**config, "responseLogprobs": True,
                                                              "logprobs": TOP_LOGPROBS}},
            {"contents": contents, "generationConfig": config})
        if not isinstance(reply, dict):
            raise NarrationError("malformed reply: not a JSON object")
        block = (reply.get("promptFeedback") or {}).get("blockReason")
        if block:
            return Reply(f"prompt blocked ({block})", refused=True)
        cands = reply.get("candidates")
        cand = cands[0] if isinstance(cands, list) and cands and isinstance(cands[0], dict) else None
        if cand is None:
            raise NarrationError("malformed reply: no candidates")
        content = cand.get("content")
        parts = content.get("parts") if isinstance(content, dict) else None
        if not isinstance(parts, list):
            reason = cand.get("finishReason")
            if reason in ("SAFETY", "PROHIBITED_CONTENT", "BLOCKLIST", "SPII", "IMAGE_SAFETY"):
                return Reply(f"answer blocked ({reason})", refused=True)
            raise NarrationError(f"malformed reply: no candidates[0].content.parts (finishReason {reason})")
        text = "".join(p.get("text") or "" for p in parts if isinstance(p, dict) and not p.get("thought"))
        return Reply(text, logprobs=_gemini_logprobs(cand.get("logprobsResult")))


def _gemini_logprobs(result) -> list | None:
    if not isinstance(result, dict) or not isinstance(result.get("chosenCandidates"), list):
        return None
    chosen, top = result["chosenCandidates"], result.get("topCandidates") or []
    try:
        return [[c["token"], float(c["logProbability"]),
                 [[a["token"], float(a["logProbability"])] for a in (top[i].get("candidates") or [])]
                 if i < len(top) else []] for i, c in enumerate(chosen)]
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


class HFJudge:
    """A local vision-language model, through the `hf:` narrator (loaded on the first answer)."""

    family = "hf"
    concurrent = False
    one_image = True  # one user turn holding one image: the InstructBLIP style, zero-shot

    def __init__(self, spec: str, name: str, device=None):
        from spom.narration.hf import HFNarrator
        from spom.narration.narrator import Decoding

        self.spec = spec
        # Greedy and short: the answer is a word (the paper gives no decoding for its judges).
        self.narrator = HFNarrator(name, Decoding(num_beams=1, max_new_tokens=32, repetition_penalty=1.0))
        if device is not None:
            self.narrator.to(device)
        self.id = f"hf:{name}@greedy-new32"

    def to(self, device) -> "HFJudge":
        self.narrator.to(device)
        return self

    def check(self) -> None:
        pass

    def ask(self, turns: list[Turn]) -> Reply:
        (turn,) = turns
        text = "".join(p for p in turn.parts if isinstance(p, str))
        (image,) = [p for p in turn.parts if not isinstance(p, str)]
        try:
            return Reply(self.narrator.describe(image.render() if isinstance(image, SideBySide) else image, text))
        except NarrationError:  # the model generated no text: an answer nobody can read
            return Reply("")


FORMS = "openai:<model>, gemini:<model> or hf:<model id or folder>"


def create_backend(spec: str, base_url: str | None = None, api_key_env: str | None = None,
                   policy: RetryPolicy | None = None, logprobs: bool = True, device=None):
    family, sep, name = spec.partition(":")
    if not sep or not name or family not in ("openai", "gemini", "hf"):
        raise SpomError(f"judge {spec!r}: expected {FORMS}")
    if family == "hf":
        if base_url:
            raise SpomError(f"judge {spec!r}: --base-url is for API judges (openai:, gemini:)")
        return HFJudge(spec, name, device)
    cls = OpenAIJudge if family == "openai" else GeminiJudge
    return cls(spec, name, base_url, api_key_env, policy, logprobs)
