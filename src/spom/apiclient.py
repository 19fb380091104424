"""JSON over HTTP for the API narrators and embedders and for spom.client: bounded retries with
exponential backoff.

Rate limits (429), server errors (5xx), timeouts and dropped connections are retried, honouring
a Retry-After header; other 4xx replies are not (retrying cannot fix the request). stdlib urllib
only: one POST of JSON, nothing that needs a client library. API keys are never read here: the
caller passes headers, so a key is looked up only when a call is really made (`api_key`).
"""

from __future__ import annotations

import email.utils
import http.client
import json
import os
import random
import socket
import time
import urllib.error
import urllib.request
from dataclasses import dataclass

from spom.errors import SpomError


class ApiError(SpomError):
    """A call that failed for good. `fatal`: no later call can succeed either (bad key, unknown
    model, server unreachable), so a whole run stops; otherwise only this item failed."""

    def __init__(self, message: str, fatal: bool = False):
        super().__init__(message)
        self.fatal = fatal


@dataclass
class RetryPolicy:
    attempts: int = 6  # calls in all, the first included
    backoff_s: float = 1.0  # wait before the 2nd call; doubled each time, ±25% jitter
    max_wait_s: float = 60.0  # cap on one wait, Retry-After included
    timeout_s: float = 120.0  # per call; a narration of 256 tokens can take a while


_RETRY_STATUS = {408, 409, 429} | set(range(500, 600))
_FATAL_STATUS = {401, 403, 404}


def _retry_after(headers) -> float | None:
    value = headers.get("Retry-After") if headers is not None else None
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)  # the HTTP-date form
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _detail(body: bytes) -> str:
    """The API's own error message when it sent one ({"error": {"message": ...}}), else the body."""
    text = body.decode("utf-8", "replace").strip()
    try:
        err = json.loads(text).get("error")
        if isinstance(err, dict) and err.get("message"):
            return str(err["message"])
    except (ValueError, AttributeError):
        pass
    return " ".join(text.split())[:200]


def post_json(url: str, body: dict, headers: dict[str, str], policy: RetryPolicy | None = None,
              what: str = "request") -> dict:
    """POST body as JSON, return the JSON reply. Raises ApiError (one line naming `what` and url)."""
    return request_json("POST", url, body, headers, policy, what)


def request_json(method: str, url: str, body: dict | None = None, headers: dict[str, str] | None = None,
                 policy: RetryPolicy | None = None, what: str = "request") -> dict:
    """One HTTP call with a JSON reply (and a JSON body, when given), retried as the module says."""
    policy = policy or RetryPolicy()
    data = None if body is None else json.dumps(body).encode()
    sent = {**({"Content-Type": "application/json"} if data is not None else {}), **(headers or {})}
    last = ""
    for attempt in range(policy.attempts):
        wait = None
        try:
            req = urllib.request.Request(url, data=data, method=method, headers=sent)
            with urllib.request.urlopen(req, timeout=policy.timeout_s) as resp:
                raw = resp.read()
            try:
                return json.loads(raw)
            except (ValueError, UnicodeDecodeError):
                raise ApiError(f"{what}: {url} replied with invalid JSON ({raw[:80]!r})") from None
        except urllib.error.HTTPError as e:
            body = e.read()
            last = f"HTTP {e.code}: {_detail(body)}"
            if e.code in _FATAL_STATUS or b"API_KEY_INVALID" in body:  # Gemini: a bad key is a 400
                raise ApiError(f"{what}: {url} {last}", fatal=True) from None
            if e.code not in _RETRY_STATUS:
                raise ApiError(f"{what}: {url} {last}") from None
            wait = _retry_after(e.headers)
        except urllib.error.URLError as e:
            reason = e.reason
            if isinstance(reason, (TimeoutError, socket.timeout)):
                last = f"timed out after {policy.timeout_s:g} s"
            else:
                last = f"cannot connect ({reason})"
        except (TimeoutError, socket.timeout):
            last = f"timed out after {policy.timeout_s:g} s"
        except (ConnectionError, http.client.HTTPException) as e:
            last = f"connection dropped ({type(e).__name__})"
        if attempt + 1 < policy.attempts:
            if wait is None:
                wait = policy.backoff_s * 2 ** attempt * random.uniform(0.75, 1.25)
            time.sleep(min(wait, policy.max_wait_s))
    fatal = last.startswith("cannot connect")
    raise ApiError(f"{what}: {url} failed after {policy.attempts} attempts ({last})", fatal=fatal)


def api_key(env_names: tuple[str, ...], required: bool, what: str) -> str | None:
    """The first set variable of env_names; called only when an uncached call must be made."""
    for name in env_names:
        if os.environ.get(name):
            return os.environ[name]
    if required:
        raise SpomError(f"{what}: no API key; set {' or '.join(env_names)}")
    return None


def api_base(url: str, default_path: str = "/v1") -> str:
    """'http://host:8000' → 'http://host:8000/v1' (OpenAI SDK convention: the base holds /v1)."""
    url = url.rstrip("/")
    if "://" not in url:
        raise SpomError(f"base URL {url!r}: expected http(s)://host[:port][/path]")
    if url.split("://", 1)[1].count("/") == 0:
        url += default_path
    return url


def ask_all(keys: list, ask, record, concurrent: bool, workers: int) -> None:
    """record(*ask(key)) for every key, as the answers arrive: in `workers` threads when the
    service takes concurrent requests. Interrupted (Ctrl-C, a fatal error), the answers that
    arrived meanwhile are recorded too before it re-raises: they are paid for."""
    if not (concurrent and workers > 1 and len(keys) > 1):
        for k in keys:
            record(*ask(k))
        return
    from concurrent.futures import ThreadPoolExecutor, as_completed

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(ask, k) for k in keys]
        recorded = set()
        try:
            for f in as_completed(futures):
                record(*f.result())
                recorded.add(f)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            for f in futures:
                if f not in recorded and f.done() and not f.cancelled() and f.exception() is None:
                    record(*f.result())
            raise
