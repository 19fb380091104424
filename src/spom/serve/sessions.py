"""Open streams of a server: a FrameStream per id, closed after `ttl_s` without use, at most
`max_open` at once."""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass


@dataclass
class Session:
    stream: object  # spom.stream.FrameStream
    last_used: float


class Sessions:
    def __init__(self, max_open: int = 64, ttl_s: float = 300.0, clock=time.monotonic):
        self.max_open, self.ttl_s, self.clock = max_open, ttl_s, clock
        self._open: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.expired = 0  # streams closed for idleness, since start

    def __len__(self) -> int:
        with self._lock:
            return len(self._open)

    def full(self) -> bool:
        self.sweep()
        return len(self) >= self.max_open

    def add(self, stream) -> str | None:
        """The new stream's id, or None when max_open are open."""
        self.sweep()
        with self._lock:
            if len(self._open) >= self.max_open:
                return None
            sid = secrets.token_urlsafe(12)
            self._open[sid] = Session(stream, self.clock())
            return sid

    def get(self, sid: str):
        """The stream of `sid` (its idle clock restarted), or None when unknown or expired."""
        self.sweep()
        with self._lock:
            s = self._open.get(sid)
            if s is None:
                return None
            s.last_used = self.clock()
            return s.stream

    def close(self, sid: str):
        with self._lock:
            s = self._open.pop(sid, None)
        return None if s is None else s.stream

    def sweep(self) -> int:
        """Close the streams idle for longer than ttl_s; how many."""
        now = self.clock()
        with self._lock:
            old = [sid for sid, s in self._open.items() if now - s.last_used > self.ttl_s]
            for sid in old:
                del self._open[sid]
            self.expired += len(old)
        return len(old)
