"""A real HTTP server on 127.0.0.1 that answers like the OpenAI chat-completions / embeddings and
Gemini generateContent APIs (their documented request and response shapes), records every request,
and misbehaves on cue: rate limits, server errors, malformed replies, slow answers.

    with FakeAPI() as api:
        api.script.append(Rule(action="429", times=1))   # the next request is rate-limited
        ... create_narrator("openai:m", base_url=api.url) ...
        api.requests  # [Request(path, headers, body), ...]

By default a chat or Gemini call is answered with a description of the image it carried; set
`api.answers` (a function of the request → a text or an Answer) to script what the model says,
with token log-probabilities (sent only when the request asks for them) or a refusal.
"""

from __future__ import annotations

import base64
import hashlib
import json
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import numpy as np

EMBED_DIM = 8


@dataclass
class Request:
    path: str
    headers: dict[str, str]
    body: dict


@dataclass
class Rule:
    """action: "429" (with Retry-After), "500", "401", "malformed" (200 with the wrong shape),
    "garbage" (200, not JSON), "sleep" (answer after `sleep` s). `when` picks requests."""
    action: str
    times: int = 1  # how many matching requests it applies to (-1: all)
    when: Callable[[Request], bool] = lambda r: True
    retry_after: str = "1"
    sleep: float = 0.0
    message: str = "Invalid request"  # the error message of a "400"


@dataclass
class Answer:
    """A scripted model answer. tokens: per generated token, its candidates as (token, logprob),
    the chosen one first; the text is then the chosen tokens joined. refusal: OpenAI's
    message.refusal, or for Gemini a prompt blocked with this blockReason."""
    text: str | None = None
    tokens: list[list[tuple[str, float]]] | None = None
    refusal: str | None = None

    def content(self) -> str | None:
        if self.text is not None or self.tokens is None:
            return self.text
        return "".join(t[0][0] for t in self.tokens)


def images_of(req: Request) -> list[bytes]:
    """Every image a chat or Gemini request carried, in order, over all its turns."""
    out = []
    for msg in req.body.get("messages", []):
        for part in msg.get("content", []) if isinstance(msg.get("content"), list) else []:
            if isinstance(part, dict) and part.get("type") == "image_url":
                out.append(base64.b64decode(part["image_url"]["url"].split(",", 1)[1]))
    for c in req.body.get("contents", []):
        for part in c.get("parts", []):
            if "inline_data" in part:
                out.append(base64.b64decode(part["inline_data"]["data"]))
    return out


def turns_of(req: Request) -> list[tuple[str, list]]:
    """(role, parts) per turn, each part a text or the bytes of an image, in either API's shape;
    roles as sent ("assistant" for OpenAI, "model" for Gemini)."""
    out = []
    for msg in req.body.get("messages", []):
        content = msg.get("content")
        parts = [content] if isinstance(content, str) else [
            p["text"] if p.get("type") == "text" else base64.b64decode(p["image_url"]["url"].split(",", 1)[1])
            for p in content]
        out.append((msg["role"], parts))
    for c in req.body.get("contents", []):
        out.append((c.get("role"), [p["text"] if "text" in p else base64.b64decode(p["inline_data"]["data"])
                                    for p in c["parts"]]))
    return out


def asks_logprobs(req: Request) -> bool:
    return bool(req.body.get("logprobs")) or bool((req.body.get("generationConfig") or {}).get("responseLogprobs"))


def image_of(req: Request) -> bytes | None:
    """The image bytes a chat or Gemini request carried."""
    for msg in req.body.get("messages", []):
        for part in msg.get("content", []):
            if isinstance(part, dict) and part.get("type") == "image_url":
                return base64.b64decode(part["image_url"]["url"].split(",", 1)[1])
    for c in req.body.get("contents", []):
        for part in c.get("parts", []):
            if "inline_data" in part:
                return base64.b64decode(part["inline_data"]["data"])
    return None


def prompt_of(req: Request) -> str:
    for msg in req.body.get("messages", []):
        for part in msg.get("content", []):
            if isinstance(part, dict) and part.get("type") == "text":
                return part["text"]
    for c in req.body.get("contents", []):
        for part in c.get("parts", []):
            if "text" in part:
                return part["text"]
    return ""


def embedding(text: str) -> list[float]:
    seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
    v = np.random.default_rng(seed).standard_normal(EMBED_DIM)
    return [float(x) for x in v / np.linalg.norm(v)]


def description(req: Request) -> str:
    """What the fake model "sees": the image's hash, so before and after images differ."""
    img = image_of(req) or b""
    return f"In the image, scene {hashlib.sha256(img).hexdigest()[:8]} is shown."


class FakeAPI:
    def __init__(self):
        self.requests: list[Request] = []
        self.script: list[Rule] = []
        self.answers: Callable[[Request], str | Answer] | None = None
        self._lock = threading.Lock()
        api = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                n = int(self.headers.get("Content-Length", 0))
                req = Request(self.path, {k.lower(): v for k, v in self.headers.items()},
                              json.loads(self.rfile.read(n) or b"{}"))
                with api._lock:
                    api.requests.append(req)
                    rule = next((r for r in api.script if r.times != 0 and r.when(req)), None)
                    if rule is not None and rule.times > 0:
                        rule.times -= 1
                try:
                    api._answer(self, req, rule)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        self._thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)

    def __enter__(self) -> "FakeAPI":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def paths(self) -> list[str]:
        return [r.path for r in self.requests]

    @staticmethod
    def _send(h, status: int, payload, headers: dict | None = None) -> None:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        h.send_response(status)
        h.send_header("Content-Type", "application/json")
        h.send_header("Content-Length", str(len(data)))
        for k, v in (headers or {}).items():
            h.send_header(k, v)
        h.end_headers()
        h.wfile.write(data)

    def _answer(self, h, req: Request, rule: Rule | None) -> None:
        action = rule.action if rule else None
        if action == "sleep":
            time.sleep(rule.sleep)
        elif action == "429":
            return self._send(h, 429, {"error": {"message": "Rate limit reached", "type": "requests",
                                                 "code": "rate_limit_exceeded"}}, {"Retry-After": rule.retry_after})
        elif action == "400":
            return self._send(h, 400, {"error": {"message": rule.message, "type": "invalid_request_error"}})
        elif action in ("500", "401"):
            msg = "Incorrect API key provided" if action == "401" else "The server had an error"
            return self._send(h, int(action), {"error": {"message": msg, "type": "server_error"}})
        elif action == "garbage":
            return self._send(h, 200, b"<html>upstream proxy error</html>")
        malformed = action == "malformed"
        scripted = self.answers(req) if self.answers is not None and not malformed else None
        answer = Answer(text=scripted) if isinstance(scripted, str) else scripted
        if req.path.endswith("/chat/completions"):
            message = {"role": "assistant", "refusal": None}
            logprobs = None
            if answer is not None and answer.refusal is not None:
                message.update(content=None, refusal=answer.refusal)
            elif answer is not None:
                message["content"] = answer.content()
                if answer.tokens and req.body.get("logprobs"):
                    k = req.body.get("top_logprobs") or 0
                    logprobs = {"content": [
                        {"token": t[0][0], "logprob": t[0][1], "bytes": list(t[0][0].encode()),
                         "top_logprobs": [{"token": a, "logprob": lp, "bytes": list(a.encode())} for a, lp in t[:k]]}
                        for t in answer.tokens], "refusal": None}
            elif not malformed:
                message["content"] = description(req)
            return self._send(h, 200, {
                "id": "chatcmpl-1", "object": "chat.completion", "created": int(time.time()),
                "model": req.body.get("model"),
                "choices": [{"index": 0, "message": message, "logprobs": logprobs, "finish_reason": "stop"}],
                "usage": {"prompt_tokens": 100, "completion_tokens": 12, "total_tokens": 112}})
        if req.path.endswith("/embeddings"):
            texts = req.body["input"]
            texts = [texts] if isinstance(texts, str) else texts
            data = [{"object": "embedding", "index": i, "embedding": embedding(t)} for i, t in enumerate(texts)]
            data.reverse()  # clients must order by index, not by position
            if malformed:
                data = data[:-1]
            return self._send(h, 200, {"object": "list", "data": data, "model": req.body.get("model"),
                                       "usage": {"prompt_tokens": 5, "total_tokens": 5}})
        if req.path.endswith(":generateContent"):
            if answer is not None and answer.refusal is not None:
                return self._send(h, 200, {"promptFeedback": {"blockReason": answer.refusal}})
            text = answer.content() if answer is not None else description(req)
            cand = {"content": {"parts": [{"text": text}], "role": "model"},
                    "finishReason": "STOP", "index": 0}
            config = req.body.get("generationConfig") or {}
            if answer is not None and answer.tokens and config.get("responseLogprobs"):
                k = config.get("logprobs") or 0
                cand["logprobsResult"] = {
                    "topCandidates": [{"candidates": [{"token": a, "tokenId": 7, "logProbability": lp}
                                                      for a, lp in t[:k]]} for t in answer.tokens],
                    "chosenCandidates": [{"token": t[0][0], "tokenId": 7, "logProbability": t[0][1]}
                                         for t in answer.tokens],
                    "logProbabilitySum": sum(t[0][1] for t in answer.tokens)}
            if malformed:
                cand = {"finishReason": "SAFETY", "index": 0}
            return self._send(h, 200, {"candidates": [cand], "usageMetadata": {
                "promptTokenCount": 300, "candidatesTokenCount": 12, "totalTokenCount": 312},
                "modelVersion": req.path.split("/models/")[1].split(":")[0]})
        self._send(h, 404, {"error": {"message": f"unknown path {req.path}"}})
