"""The HTTP service: `create_app(predictor, ServeConfig(...))`, run by `spom serve`.

Endpoints (JSON bodies with base64-encoded image files, or multipart forms with the same field
names; answers are JSON, errors `{"error": {"message", "field"}}` with a 4xx naming the field):

    POST   /v1/predict               {instruction, before, after} → the decision and P(success)
    POST   /v1/predict/batch         {items: [{instruction, before, after}, ...]}
    POST   /v1/streams               {instruction, before[, confirm]} → {id, ...}  (201)
    POST   /v1/streams/{id}/frames   {frame} → P(success) of the frame, the alarm
    DELETE /v1/streams/{id}
    GET    /healthz  /v1/model  /metrics (Prometheus text)

Limits: the body size (413), the pixel count of each image (decompression bombs, 422), the
time to decode one (422), requests in progress at once (503 + Retry-After past it), open
streams (429 + Retry-After; idle ones expire). With an API key, every endpoint but /healthz
wants `Authorization: Bearer KEY`, compared in constant time (401).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import json
import logging
import re
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import asdict, dataclass

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException

from spom.data.images import decode_image
from spom.errors import SpomError, require
from spom.serve.sessions import Sessions
from spom.serve.worker import ModelWorker
from spom.version import __version__

log = logging.getLogger("spom.serve")


@dataclass
class ServeConfig:
    host: str = "127.0.0.1"  # loopback unless told: a robot's own machine
    port: int = 8000
    api_key: str | None = None  # the key itself (spom serve reads it from --api-key-env)
    max_body_mb: float = 32.0
    max_pixels: int = 25_000_000  # per image: 5000x5000
    decode_timeout_s: float = 10.0
    max_in_flight: int = 64  # requests in progress at once; past it 503 + Retry-After
    max_batch: int = 16  # pairs in one forward of the micro-batcher
    batch_wait_ms: float = 0.0  # how long a forward waits for more pairs (0: takes those queued meanwhile)
    max_batch_items: int = 64  # items of one /v1/predict/batch request
    max_streams: int = 64
    stream_ttl_s: float = 300.0  # an idle stream closes after this long
    graceful_shutdown_s: float = 30.0  # SIGTERM: in-flight requests get this long to finish

    def __post_init__(self):
        for name in ("max_body_mb", "decode_timeout_s", "stream_ttl_s", "graceful_shutdown_s"):
            v = getattr(self, name)
            require(isinstance(v, (int, float)) and v > 0, name, "must be a positive number", v)
        for name in ("max_pixels", "max_in_flight", "max_batch", "max_batch_items", "max_streams"):
            v = getattr(self, name)
            require(isinstance(v, int) and v >= 1, name, "must be an integer of at least 1", v)
        require(isinstance(self.batch_wait_ms, (int, float)) and self.batch_wait_ms >= 0, "batch_wait_ms",
                "must be a number >= 0", self.batch_wait_ms)
        require(isinstance(self.port, int) and 0 <= self.port < 65536, "port", "must be in 0-65535", self.port)

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)


class RequestError(Exception):
    """A request the client must fix: answered with `status` and a message naming the field."""

    def __init__(self, status: int, field: str | None, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.field, self.message, self.headers = status, field, message, headers


def _error(status: int, message: str, field: str | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": {"message": message, "field": field}}, status, headers=headers)


# Endpoint labels for metrics: route templates, so stream ids do not each make a series.
_ROUTES = [(re.compile(r"^/v1/streams/[^/]+/frames$"), "/v1/streams/{id}/frames"),
           (re.compile(r"^/v1/streams/[^/]+$"), "/v1/streams/{id}")]
_KNOWN = {"/v1/predict", "/v1/predict/batch", "/v1/streams", "/v1/model", "/healthz", "/metrics"}


def _endpoint(path: str) -> str:
    if path in _KNOWN:
        return path
    return next((label for pattern, label in _ROUTES if pattern.match(path)), "other")


class _Guard:
    """Pure ASGI middleware: metrics, the API key, the body-size header check and the
    in-flight limit, before any endpoint runs."""

    def __init__(self, app, config: ServeConfig, metrics: dict, state: dict):
        self.app, self.config, self.metrics, self.state = app, config, metrics, state

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        endpoint, started, status = _endpoint(scope["path"]), time.perf_counter(), [500]

        async def send_status(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            refusal = self._refusal(scope, endpoint)
            if refusal is not None:
                if refusal.status_code == 413:
                    await _drain(receive, 4 * self.config.max_body_bytes)
                return await refusal(scope, receive, send_status)
            counted = scope["method"] == "POST"
            if counted:
                self.state["in_flight"] += 1
            try:
                await self.app(scope, receive, send_status)
            finally:
                if counted:
                    self.state["in_flight"] -= 1
        finally:
            m = self.metrics
            m["requests"].labels(endpoint, str(status[0])).inc()
            if status[0] >= 400:
                m["errors"].labels(endpoint).inc()
            m["latency"].labels(endpoint).observe(time.perf_counter() - started)

    def _refusal(self, scope, endpoint: str):
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        key = self.config.api_key
        if key is not None and endpoint != "/healthz":
            given = headers.get("authorization", "")
            want = f"Bearer {key}"
            if not hmac.compare_digest(given.encode(), want.encode()):
                return _error(401, "missing or wrong API key (send Authorization: Bearer KEY)", "Authorization",
                              {"WWW-Authenticate": "Bearer"})
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return _error(400, f"Content-Length {length!r} is not a number", "Content-Length")
            if int(length) > self.config.max_body_bytes:
                return _error(413, f"body of {int(length):,} bytes is over the {self.config.max_body_bytes:,}-byte "
                                   "limit", "body")
        if scope["method"] == "POST" and self.state["in_flight"] >= self.config.max_in_flight:
            return _error(503, f"busy: {self.config.max_in_flight} requests in progress; retry shortly", None,
                          {"Retry-After": "1"})
        return None


async def _drain(receive, limit: int) -> None:
    """Read and drop a refused body (up to `limit` bytes), so the client, still sending it, gets
    the 413 instead of a broken pipe."""
    seen = 0
    while seen <= limit:
        message = await receive()
        if message["type"] != "http.request":
            return
        seen += len(message.get("body", b""))
        if not message.get("more_body"):
            return


def create_app(predictor, config: ServeConfig | None = None, model_name: str = "spom") -> FastAPI:
    """The app for one loaded Predictor; the model thread starts with the app and ends after the
    last queued job when it shuts down."""
    config = config or ServeConfig()
    registry = CollectorRegistry()  # this app's own: two apps in one process do not mix
    sessions = Sessions(config.max_streams, config.stream_ttl_s)
    metrics = {
        "requests": Counter("spom_requests", "HTTP requests by endpoint and status", ["endpoint", "status"],
                            registry=registry),
        "errors": Counter("spom_request_errors", "requests answered with a 4xx or 5xx", ["endpoint"],
                          registry=registry),
        "latency": Histogram("spom_request_latency_seconds", "time from request to answer", ["endpoint"],
                             buckets=(.005, .01, .025, .05, .1, .25, .5, 1, 2.5, 5, 10), registry=registry),
        "batch": Histogram("spom_batch_size", "pairs in one model forward", buckets=(1, 2, 4, 8, 16, 32, 64),
                           registry=registry),
    }
    Gauge("spom_open_streams", "streams open now", registry=registry).set_function(lambda: len(sessions))
    state = {"in_flight": 0, "worker": None}
    Gauge("spom_in_flight_requests", "POST requests in progress", registry=registry).set_function(
        lambda: state["in_flight"])
    decoders = ThreadPoolExecutor(max_workers=2, thread_name_prefix="spom-decode")

    @asynccontextmanager
    async def lifespan(app):
        state["worker"] = ModelWorker(predictor, config.max_batch, config.batch_wait_ms, metrics["batch"].observe)

        async def sweep():  # idle streams close even when no request comes
            while True:
                await asyncio.sleep(min(config.stream_ttl_s, 30.0) / 2)
                sessions.sweep()

        sweeper = asyncio.create_task(sweep())
        try:
            yield
        finally:
            sweeper.cancel()
            await asyncio.get_running_loop().run_in_executor(None, state["worker"].stop)
            decoders.shutdown(wait=False)

    app = FastAPI(title="spom", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None)
    app.add_middleware(_Guard, config=config, metrics=metrics, state=state)

    @app.exception_handler(RequestError)
    async def request_error(_, e: RequestError):
        return _error(e.status, e.message, e.field, e.headers)

    @app.exception_handler(HTTPException)
    async def http_error(_, e: HTTPException):
        return _error(e.status_code, str(e.detail), None, getattr(e, "headers", None))

    @app.exception_handler(Exception)
    async def internal_error(_, e: Exception):
        log.exception("internal error")
        return _error(500, f"internal error ({type(e).__name__}); see the server log")

    # -- reading requests ------------------------------------------------------------------------
    async def read_fields(request: Request) -> dict:
        """The request's fields: a JSON object, or a multipart form (files as bytes)."""
        body, limit = bytearray(), config.max_body_bytes
        async for chunk in request.stream():  # chunked bodies have no Content-Length to check
            body += chunk
            if len(body) > limit:
                raise RequestError(413, "body", f"body is over the {limit:,}-byte limit")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype == "multipart/form-data":
            request._body = bytes(body)  # read once, with the limit; the form parser reads it from here
            try:
                form = await request.form(max_files=16, max_fields=16, max_part_size=limit)
            except HTTPException as e:
                raise RequestError(400, "body", f"malformed multipart body ({e.detail})") from None
            fields = {}
            for name, value in form.multi_items():
                fields[name] = await value.read() if isinstance(value, UploadFile) else value
            return fields
        if ctype not in ("application/json", ""):
            raise RequestError(415, "Content-Type", f"expected application/json or multipart/form-data, got {ctype}")
        try:
            obj = json.loads(bytes(body))
        except (ValueError, UnicodeDecodeError, RecursionError) as e:  # RecursionError: nested too deep
            raise RequestError(400, "body", f"malformed JSON ({e})") from None
        if not isinstance(obj, dict):
            raise RequestError(400, "body", f"expected a JSON object, got {type(obj).__name__}")
        return obj

    def text(fields: dict, name: str, where: str = "") -> str:
        value = fields.get(name)
        if value is None:
            raise RequestError(422, where + name, f"field {where + name!r} is missing")
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        if not isinstance(value, str) or not value.strip():
            raise RequestError(422, where + name, f"field {where + name!r} must be a non-empty instruction")
        return value

    async def image(fields: dict, name: str, where: str = ""):
        field = where + name
        value = fields.get(name)
        if value is None:
            raise RequestError(422, field, f"field {field!r} is missing (an image file, base64 in JSON)")
        if isinstance(value, str):
            try:
                value = base64.b64decode(value, validate=True)
            except (binascii.Error, ValueError):
                raise RequestError(422, field, f"field {field!r} is not base64-encoded image data") from None
        if not isinstance(value, bytes):
            raise RequestError(422, field, f"field {field!r} must be base64 text, got {type(value).__name__}")
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(loop.run_in_executor(decoders, decode_image, value, field,
                                                               config.max_pixels), config.decode_timeout_s)
        except asyncio.TimeoutError:
            raise RequestError(422, field, f"image {field!r} took over {config.decode_timeout_s:g} s to decode") \
                from None
        except SpomError as e:
            raise RequestError(422, field, str(e)) from None

    async def images(fields: dict, names: tuple[str, ...], where: str = "") -> list:
        """Decoded in parallel; a problem is reported for the first field in order."""
        done = await asyncio.gather(*(image(fields, n, where) for n in names), return_exceptions=True)
        for d in done:
            if isinstance(d, BaseException):
                raise d
        return done

    async def on_model(future):
        """The worker's answer; a SpomError about the input is the client's (422)."""
        try:
            return await asyncio.wrap_future(future)
        except SpomError as e:
            raise RequestError(422, None, str(e)) from None

    def answer(p: float, started: float) -> dict:
        return {**predictor.decision(p), "model": model_name, "representations": predictor.representations,
                "latency_ms": round((time.perf_counter() - started) * 1000, 3)}

    # -- endpoints -------------------------------------------------------------------------------
    @app.get("/healthz")
    async def healthz():
        return {"status": "ok"}

    @app.get("/v1/model")
    async def model():
        c = predictor.config
        return {"model": model_name, "preset": c["preset"].get("name"), "spom_version": __version__,
                "checkpoint_spom_version": c.get("spom_version"), "representations": predictor.representations,
                "device": predictor.device, "operating_point": predictor.operating_point.to_dict(),
                "operating_points": c.get("operating_points", {}), "stream_confirm": c.get("stream_confirm"),
                "decoder": c["preset"].get("decoder"), "backbones": c.get("backbones"),
                "limits": {k: v for k, v in asdict(config).items() if k not in ("api_key", "host", "port")}}

    @app.get("/metrics")
    async def prometheus():
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    @app.post("/v1/predict")
    async def predict(request: Request):
        started = time.perf_counter()
        fields = await read_fields(request)
        instruction = text(fields, "instruction")
        before, after = await images(fields, ("before", "after"))
        p = await on_model(state["worker"].pair(instruction, before, after))
        return answer(p, started)

    @app.post("/v1/predict/batch")
    async def predict_batch(request: Request):
        started = time.perf_counter()
        items = (await read_fields(request)).get("items")
        if not isinstance(items, list) or not items:
            raise RequestError(422, "items", "field 'items' must be a non-empty list of {instruction, before, after}")
        if len(items) > config.max_batch_items:
            raise RequestError(413, "items", f"{len(items)} items is over the limit of {config.max_batch_items}")
        pairs = []
        for i, item in enumerate(items):
            where = f"items[{i}]."
            if not isinstance(item, dict):
                raise RequestError(422, f"items[{i}]", f"items[{i}] must be an object")
            pairs.append((text(item, "instruction", where), *await images(item, ("before", "after"), where)))
        probs = await asyncio.gather(*(on_model(state["worker"].pair(*pair)) for pair in pairs))
        return {"results": [predictor.decision(p) for p in probs], "n": len(probs), "model": model_name,
                "representations": predictor.representations,
                "latency_ms": round((time.perf_counter() - started) * 1000, 3)}

    @app.post("/v1/streams", status_code=201)
    async def open_stream(request: Request):
        fields = await read_fields(request)
        instruction = text(fields, "instruction")
        confirm = fields.get("confirm")
        if confirm is not None:
            try:
                confirm = int(confirm)
            except (TypeError, ValueError):
                raise RequestError(422, "confirm", f"field 'confirm' must be an integer (got {confirm!r})") from None
            if confirm < 1:
                raise RequestError(422, "confirm", f"field 'confirm' must be at least 1 (got {confirm})")
        if sessions.full():
            raise RequestError(429, None, f"{config.max_streams} streams are open: close one "
                               "(DELETE /v1/streams/{id}) or wait for an idle one to expire",
                               {"Retry-After": str(int(min(config.stream_ttl_s, 60)))})
        before = await image(fields, "before")
        stream = await on_model(state["worker"].call(lambda: predictor.stream(instruction, before, confirm)))
        sid = sessions.add(stream)
        if sid is None:
            raise RequestError(429, None, f"{config.max_streams} streams are open", {"Retry-After": "1"})
        return {"id": sid, "instruction": instruction, "threshold": stream.threshold, "confirm": stream.confirm,
                "operating_point": predictor.operating_point.name, "expires_after_idle_s": config.stream_ttl_s}

    def open_session(sid: str):
        stream = sessions.get(sid)
        if stream is None:
            raise RequestError(404, "id", f"stream {sid!r} is unknown, closed or expired "
                               f"(streams close after {config.stream_ttl_s:g} s idle)")
        return stream

    @app.post("/v1/streams/{sid}/frames")
    async def push_frame(sid: str, request: Request):
        started = time.perf_counter()
        stream = open_session(sid)
        frame = await image(await read_fields(request), "frame")
        p = await on_model(state["worker"].call(lambda: stream.push(frame)))
        d = predictor.operating_point.decide(p)
        return {"id": sid, "index": len(stream) - 1, "p_success": p, "decision": d, "alarm": stream.alarm,
                "first_success_frame": stream.first_success_frame,
                "latency_ms": round((time.perf_counter() - started) * 1000, 3)}

    @app.delete("/v1/streams/{sid}")
    async def close_stream(sid: str):
        open_session(sid)
        stream = sessions.close(sid)
        return {"id": sid, "closed": True, "frames": len(stream), "alarm": stream.alarm,
                "first_success_frame": stream.first_success_frame}

    return app


def serve(predictor, config: ServeConfig, model_name: str) -> None:
    """Run until SIGTERM / Ctrl-C; in-flight requests get graceful_shutdown_s to finish."""
    import uvicorn

    app = create_app(predictor, config, model_name)
    uvicorn.run(app, host=config.host, port=config.port, log_level="info", access_log=False,
                timeout_graceful_shutdown=config.graceful_shutdown_s)
