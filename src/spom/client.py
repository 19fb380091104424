"""A robot program's side of `spom serve`: the in-process API over HTTP.

    client = Client("http://127.0.0.1:8000", api_key=os.environ.get("SPOM_API_KEY"))
    p = client.predict("open the drawer", "before.jpg", "after.jpg")          # P(success)
    answer = client.decide("open the drawer", "before.jpg", "after.jpg")      # + decision
    with client.stream("open the drawer", before) as stream:
        for frame in camera:
            stream.push(frame)
            if stream.alarm:
                break

Images are sent as their files' bytes (paths, bytes) or PNG-encoded (PIL images, arrays: PNG is
lossless, so the server sees the same pixels). stdlib only (spom.apiclient): busy answers (503)
and dropped connections are retried with backoff; anything else raises an ApiError (a
SpomError) carrying the server's message.
"""

from __future__ import annotations

import base64
import io
from pathlib import Path

import numpy as np

from spom.apiclient import RetryPolicy, request_json
from spom.errors import SpomError


def encode_image(image, name: str = "image") -> str:
    """base64 of an image file's bytes: a path, bytes, PIL image or HxW(x3|4) array."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
    elif isinstance(image, (str, Path)):
        path = Path(image)
        if not path.is_file():
            raise SpomError(f"{name} {path}: no such image file")
        data = path.read_bytes()
    else:
        from PIL import Image

        if isinstance(image, np.ndarray):
            from spom.data.images import array_to_rgb

            image = Image.fromarray(array_to_rgb(image, name))
        if not isinstance(image, Image.Image):
            raise SpomError(f"{name}: expected a path, bytes, PIL image or array, got {type(image).__name__}")
        buf = io.BytesIO()
        image.save(buf, format="PNG", compress_level=1)  # fast: the link is local
        data = buf.getvalue()
    return base64.b64encode(data).decode("ascii")


class Client:
    def __init__(self, url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout_s: float = 60.0,
                 attempts: int = 4):
        if "://" not in url:
            raise SpomError(f"spom server URL {url!r}: expected http://host:port")
        self.url = url.rstrip("/")
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.policy = RetryPolicy(attempts=attempts, backoff_s=0.2, max_wait_s=5.0, timeout_s=timeout_s)

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        return request_json(method, self.url + path, body, self.headers, self.policy, what="spom server")

    def health(self) -> dict:
        return self._call("GET", "/healthz")

    def model(self) -> dict:
        """The server's model: preset, representations, operating points, device, limits."""
        return self._call("GET", "/v1/model")

    def decide(self, instruction: str, before, after) -> dict:
        """{p_success, success, decision, threshold, operating_point, model, representations, latency_ms}."""
        return self._call("POST", "/v1/predict", {"instruction": instruction, "before": encode_image(before, "before"),
                                                  "after": encode_image(after, "after")})

    def predict(self, instruction: str, before, after) -> float:
        """P(success), as `spom.load(ckpt).predict` gives it."""
        return float(self.decide(instruction, before, after)["p_success"])

    def decide_many(self, instructions: list[str], befores: list, afters: list) -> list[dict]:
        if not len(instructions) == len(befores) == len(afters):
            raise SpomError(f"decide_many: {len(instructions)} instructions, {len(befores)} befores, "
                            f"{len(afters)} afters")
        items = [{"instruction": t, "before": encode_image(b, f"befores[{i}]"),
                  "after": encode_image(a, f"afters[{i}]")} for i, (t, b, a) in enumerate(zip(instructions, befores, afters))]
        return self._call("POST", "/v1/predict/batch", {"items": items})["results"]

    def predict_many(self, instructions: list[str], befores: list, afters: list) -> np.ndarray:
        return np.array([r["p_success"] for r in self.decide_many(instructions, befores, afters)], dtype=np.float64)

    def stream(self, instruction: str, before, confirm: int | None = None) -> "RemoteStream":
        """A stream on the server (`Predictor.stream` over HTTP); close it, or use `with`."""
        body = {"instruction": instruction, "before": encode_image(before, "before")}
        if confirm is not None:
            body["confirm"] = confirm
        return RemoteStream(self, self._call("POST", "/v1/streams", body))


class RemoteStream:
    """push(frame) → P(success); alarm, first_success_frame, probs as on a FrameStream."""

    def __init__(self, client: Client, opened: dict):
        self.client, self.id = client, opened["id"]
        self.threshold, self.confirm = opened["threshold"], opened["confirm"]
        self.probs: list[float] = []
        self.alarm, self.first_success_frame, self.last = False, None, None
        self.closed = False

    def push(self, frame) -> float:
        r = self.client._call("POST", f"/v1/streams/{self.id}/frames",
                              {"frame": encode_image(frame, f"frame {len(self.probs)}")})
        self.last = r
        self.probs.append(float(r["p_success"]))
        self.alarm, self.first_success_frame = bool(r["alarm"]), r["first_success_frame"]
        return self.probs[-1]

    def close(self) -> dict | None:
        """Close it on the server (once; None when already closed here)."""
        if self.closed:
            return None
        self.closed = True
        return self.client._call("DELETE", f"/v1/streams/{self.id}")

    def __len__(self) -> int:
        return len(self.probs)

    def __enter__(self) -> "RemoteStream":
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.close()
        except SpomError:
            if exc[0] is None:  # an expired stream is already closed; do not hide the first error
                raise
