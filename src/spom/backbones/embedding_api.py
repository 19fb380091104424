"""Embedding APIs as text backbones: "openai-embed:<model>", e.g. openai-embed:text-embedding-3-large.

POST {base}/embeddings (OpenAI-compatible: OpenAI, vLLM, Ollama, LM Studio, ...) with a batch of
texts; output `pooled` (1 × dim), the vectors as the API returns them. Base from
$OPENAI_EMBED_BASE_URL, else $OPENAI_BASE_URL, else https://api.openai.com/v1 (so narrating on a
local server and embedding on another works); key from $OPENAI_EMBED_API_KEY or $OPENAI_API_KEY,
needed by api.openai.com only.

The backbone id names the model alone, not the server: the same model gives the same vectors
wherever it is served, so features cached once are reused. Creating the backbone reads no key and
opens no connection; both happen only when the feature cache misses.
"""

from __future__ import annotations

import os

import torch

from spom.apiclient import RetryPolicy, api_base, api_key, post_json
from spom.backbones.registry import Backbone, register_prefix
from spom.errors import SpomError

DEFAULT_BASE = "https://api.openai.com/v1"
# Known output sizes; another model's size is learned from its first reply.
KNOWN_DIMS = {"text-embedding-3-large": 3072, "text-embedding-3-small": 1536,
              "text-embedding-ada-002": 1536}


class OpenAIEmbeddings(Backbone):
    kind = "text"

    def __init__(self, model: str, base_url: str | None = None, policy: RetryPolicy | None = None):
        self.model = model
        self.id = f"openai-embed:{model}"
        self._base_url = base_url
        self.policy = policy or RetryPolicy()
        self.outputs = {"pooled": (1, KNOWN_DIMS.get(model, 0))}

    @property
    def base(self) -> str:
        # Read at call time, so a run configured after import (or in a test) points where it should.
        env = os.environ.get("OPENAI_EMBED_BASE_URL") or os.environ.get("OPENAI_BASE_URL")
        return api_base(self._base_url or env or DEFAULT_BASE)

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        base = self.base
        what = f"embedding backbone {self.id}"
        key = api_key(("OPENAI_EMBED_API_KEY", "OPENAI_API_KEY"), base == DEFAULT_BASE, what)
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        reply = post_json(f"{base}/embeddings", {"model": self.model, "input": list(batch),
                                                  "encoding_format": "float"}, headers, self.policy, what)
        vectors = _vectors(reply, len(batch), what)
        dim = len(vectors[0])
        if self.outputs["pooled"][1] not in (0, dim):
            raise SpomError(f"{what}: reply vectors have {dim} dimensions, expected {self.outputs['pooled'][1]}")
        self.outputs = {"pooled": (1, dim)}
        return {"pooled": torch.tensor(vectors, dtype=torch.float32)[:, None, :]}


def _vectors(reply, n: int, what: str) -> list[list[float]]:
    """data[i].embedding ordered by data[i].index; anything else is a malformed reply."""
    data = reply.get("data") if isinstance(reply, dict) else None
    if not isinstance(data, list) or len(data) != n:
        got = len(data) if isinstance(data, list) else "no"
        raise SpomError(f"{what}: malformed reply ({got} embeddings for {n} texts)")
    try:
        rows = sorted(data, key=lambda d: d["index"])
        vectors = [[float(x) for x in d["embedding"]] for d in rows]
    except (KeyError, TypeError, ValueError):
        raise SpomError(f"{what}: malformed reply (data[] without index / numeric embedding)") from None
    if [d["index"] for d in rows] != list(range(n)) or len({len(v) for v in vectors}) != 1 or not vectors[0]:
        raise SpomError(f"{what}: malformed reply (indices or vector sizes do not match the batch)")
    return vectors


register_prefix("openai-embed")(OpenAIEmbeddings)
