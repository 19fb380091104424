"""`spom serve`: a checkpoint behind HTTP (spom.serve.app), for robot programs and spom.client."""

from __future__ import annotations

import importlib.util
import os

from spom.cli.common import operating_point_arg, runtime_args
from spom.errors import SpomError


def register(sub) -> None:
    s = sub.add_parser("serve", help="serve a checkpoint over HTTP (needs pip install 'spom[serve]')")
    s.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default: %(default)s, loopback only)")
    s.add_argument("--port", type=int, default=8000, help="(default: %(default)s)")
    s.add_argument("--api-key-env", default=None, metavar="VAR",
                   help="environment variable holding the API key clients send as 'Authorization: Bearer KEY'")
    s.add_argument("--max-streams", type=int, default=64, help="open streams at most (default: %(default)s)")
    s.add_argument("--stream-ttl", type=float, default=300.0,
                   help="seconds after which an idle stream closes (default: %(default)s)")
    s.add_argument("--max-in-flight", type=int, default=64,
                   help="requests in progress at once; past it 503 + Retry-After (default: %(default)s)")
    s.add_argument("--max-body-mb", type=float, default=32.0, help="request body size limit (default: %(default)s)")
    s.add_argument("--max-pixels", type=int, default=25_000_000,
                   help="pixels per image, checked before decoding (default: %(default)s)")
    s.add_argument("--batch-wait-ms", type=float, default=0.0,
                   help="how long a forward waits for more concurrent requests (default: %(default)s: it takes the ones "
                        "queued while the last forward ran)")
    s.add_argument("--max-batch", type=int, default=16, help="pairs in one forward (default: %(default)s)")
    operating_point_arg(s)
    runtime_args(s)
    s.set_defaults(func=run)


def run(a) -> None:
    missing = [m for m in ("fastapi", "uvicorn", "multipart", "prometheus_client") if importlib.util.find_spec(m) is None]
    if missing:
        raise SpomError(f"spom serve needs {', '.join(missing)}: pip install 'spom[serve]'")
    from spom.predict import Predictor
    from spom.serve.app import ServeConfig, serve

    key = None
    if a.api_key_env:
        key = os.environ.get(a.api_key_env)
        if not key:
            raise SpomError(f"--api-key-env {a.api_key_env}: the variable is not set (or empty)")
    config = ServeConfig(host=a.host, port=a.port, api_key=key, max_body_mb=a.max_body_mb, max_pixels=a.max_pixels,
                         max_in_flight=a.max_in_flight, max_batch=a.max_batch, batch_wait_ms=a.batch_wait_ms,
                         max_streams=a.max_streams, stream_ttl_s=a.stream_ttl)
    pred = Predictor.load(a.checkpoint, a.device, a.precision, a.operating_point)
    print(f"spom serve: {a.checkpoint} on http://{a.host}:{a.port} (device {pred.device}, operating point "
          f"{pred.operating_point.name}, API key {'required' if key else 'off'})", flush=True)
    serve(pred, config, str(a.checkpoint))
