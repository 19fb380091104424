"""A real HTTP server on 127.0.0.1 that answers like the OpenAI chat-completions / embeddings and
Gemini generateContent APIs (their documented request and response shapes), records every request,
and misbehaves on cue: rate limits, server errors, malformed replies, slow answers.

    with FakeAPI() as api:
        api.script.append(Rule(action="429", times=1))   # the next request is rate-limited
        ... create_narrator("openai:m", base_url=api.url) ...
        api.requests  # [Request(path, headers, body), ...]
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
        elif action in ("500", "401"):
            msg = "Incorrect API key provided" if action == "401" else "The server had an error"
            return self._send(h, int(action), {"error": {"message": msg, "type": "server_error"}})
        elif action == "garbage":
            return self._send(h, 200, b"<html>upstream proxy error</html>")
        malformed = action == "malformed"
        if req.path.endswith("/chat/completions"):
            message = {"role": "assistant", "refusal": None}
            if not malformed:
                message["content"] = description(req)
            return self._send(h, 200, {
                "id": "chatcmpl-1", "object": "chat.completion", "created": int(time.time()),
                "model": req.body.get("model"),
                "choices": [{"index": 0, "message": message, "logprobs": None, "finish_reason": "stop"}],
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
            cand = {"content": {"parts": [{"text": description(req)}], "role": "model"},
                    "finishReason": "STOP", "index": 0}
            if malformed:
                cand = {"finishReason": "SAFETY", "index": 0}
            return self._send(h, 200, {"candidates": [cand], "usageMetadata": {
                "promptTokenCount": 300, "candidatesTokenCount": 12, "totalTokenCount": 312},
                "modelVersion": req.path.split("/models/")[1].split(":")[0]})
        self._send(h, 404, {"error": {"message": f"unknown path {req.path}"}})
