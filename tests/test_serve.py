"""`spom serve` as a robot program meets it: the real server in a subprocess on 127.0.0.1, spoken
to over HTTP by spom.client and by hand-made requests."""

import base64
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from spom.client import Client  # noqa: E402
from spom.errors import SpomError  # noqa: E402

KEY = "test-key-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint, *extra):
    port = free_port()
    env = {**os.environ, "SPOM_TEST_KEY": KEY}
    proc = subprocess.Popen([sys.executable, "-m", "spom.cli", "serve", "--checkpoint", str(checkpoint),
                             "--port", str(port), "--api-key-env", "SPOM_TEST_KEY", "--device", "cpu",
                             "--threads", "1", *map(str, extra)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"server exited: {proc.stdout.read()}")
        try:
            with urllib.request.urlopen(url + "/healthz", timeout=2) as r:
                if r.status == 200:
                    return proc, url
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("server did not start in 120 s")


def stop(proc) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.fixture(scope="module")
def server(trained_run):
    proc, url = start_server(trained_run / "checkpoint", "--max-streams", 2, "--stream-ttl", 4,
                             "--max-body-mb", 1, "--max-pixels", 1_000_000, "--max-in-flight", 3)
    yield url
    assert stop(proc) == -signal.SIGTERM  # after a clean shutdown, uvicorn re-raises the signal


@pytest.fixture(scope="module")
def local(trained_run):
    import spom

    return spom.load(trained_run / "checkpoint", device="cpu")


@pytest.fixture(scope="module")
def client(server):
    return Client(server, api_key=KEY)


def call(url, path, body=None, method=None, headers=None, key=KEY, raw=None, ctype="application/json"):
    """(status, JSON reply, headers) of one request, errors included."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    h = {**({"Authorization": f"Bearer {key}"} if key else {}), **(headers or {})}
    if data is not None and ctype:
        h["Content-Type"] = ctype
    req = urllib.request.Request(url + path, data=data, method=method or ("POST" if data is not None else "GET"),
                                 headers=h)
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read() or b"null"), r.headers
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null"), e.headers


def b64(path_or_bytes) -> str:
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else open(path_or_bytes, "rb").read()
    return base64.b64encode(data).decode()


def png(array) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def multipart(fields: dict) -> tuple[bytes, str]:
    boundary = "spomtestboundary"
    parts = []
    for name, value in fields.items():
        if isinstance(value, bytes):
            head = f'Content-Disposition: form-data; name="{name}"; filename="{name}.jpg"\r\nContent-Type: image/jpeg'
        else:
            head, value = f'Content-Disposition: form-data; name="{name}"', value.encode()
        parts.append(f"--{boundary}\r\n{head}\r\n\r\n".encode() + value + b"\r\n")
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


# -- the API key, health, model ---------------------------------------------------------------

def test_api_key_is_required_except_for_health(server, test_episode):
    assert call(server, "/healthz", key=None)[0] == 200
    for key in (None, "wrong", KEY + "x"):
        status, reply, headers = call(server, "/v1/model", key=key)
        assert status == 401 and "API key" in reply["error"]["message"] and headers["WWW-Authenticate"] == "Bearer"
    status, _, _ = call(server, "/v1/predict", {"instruction": "x"}, key="wrong")
    assert status == 401


def test_model_endpoint_says_what_runs(client, local):
    m = client.model()
    assert m["representations"] == local.representations and m["device"].startswith("cpu")
    assert m["operating_point"]["name"] == "default" and "conformal:0.1" in m["operating_points"]
    assert m["stream_confirm"] == local.config["stream_confirm"] and m["limits"]["max_streams"] == 2
    assert "api_key" not in m["limits"]


# -- predictions --------------------------------------------------------------------------------

def test_predict_over_http_equals_in_process(client, local, test_episode):
    e = test_episode
    answer = client.decide(e.instruction, e.before, e.after)
    want = local.predict(e.instruction, e.before, e.after)
    assert answer["p_success"] == pytest.approx(want, abs=1e-5)
    assert answer["decision"] == ("success" if want >= 0.5 else "failure") and answer["success"] == (want >= 0.5)
    assert answer["operating_point"] == "default" and answer["threshold"] == 0.5
    assert answer["representations"] == local.representations and answer["latency_ms"] > 0
    # arrays (sent as PNG) and grayscale / RGBA images are taken too
    rgb = np.asarray(Image.open(e.after).convert("RGB"))
    assert client.predict(e.instruction, e.before, rgb) == pytest.approx(local.predict(e.instruction, e.before, rgb),
                                                                         abs=1e-5)
    gray = png(rgb[:, :, 0])
    rgba = png(np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]))
    for img in (gray, rgba):
        assert 0 <= client.predict(e.instruction, e.before, img) <= 1


def test_multipart_predict_equals_json(server, client, test_episode):
    e = test_episode
    body, ctype = multipart({"instruction": e.instruction, "before": e.before.read_bytes(), "after": e.after.read_bytes()})
    status, reply, _ = call(server, "/v1/predict", raw=body, ctype=ctype)
    assert status == 200, reply
    assert reply["p_success"] == pytest.approx(client.predict(e.instruction, e.before, e.after), abs=1e-9)
    status, reply, _ = call(server, "/v1/predict", raw=body[: len(body) // 2], ctype=ctype)  # truncated
    assert 400 <= status < 500 and reply["error"]["message"]


def test_batch_equals_in_process_and_names_the_bad_item(server, client, local, synthetic_dataset):
    from spom.data.layout import read_dataset

    eps = read_dataset(synthetic_dataset).split("test")[:5]
    args = ([e.instruction for e in eps], [e.before for e in eps], [e.after for e in eps])
    np.testing.assert_allclose(client.predict_many(*args), local.predict_many(*args), atol=1e-5)
    items = [{"instruction": e.instruction, "before": b64(e.before), "after": b64(e.after)} for e in eps[:3]]
    items[1]["after"] = b64(eps[1].after.read_bytes()[:100])  # a truncated JPEG
    status, reply, _ = call(server, "/v1/predict/batch", {"items": items})
    assert status == 422 and reply["error"]["field"] == "items[1].after"
    status, reply, _ = call(server, "/v1/predict/batch", {"items": []})
    assert status == 422 and reply["error"]["field"] == "items"


def test_concurrent_clients_get_their_own_answers(client, local, synthetic_dataset):
    """Concurrent requests are micro-batched into shared forwards: each still gets its own P."""
    from spom.data.layout import read_dataset

    eps = read_dataset(synthetic_dataset).split("test")
    want = {e.id: local.predict(e.instruction, e.before, e.after) for e in eps}
    got, errors = {}, []

    def one(e):
        try:
            got[e.id] = client.predict(e.instruction, e.before, e.after)
        except Exception as ex:  # reported below
            errors.append(ex)

    threads = [threading.Thread(target=one, args=(e,)) for e in eps[:3]]  # max_in_flight is 3
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for k, p in got.items():
        assert p == pytest.approx(want[k], abs=1e-5)


@pytest.mark.parametrize("body, field, words", [
    (b"{not json", "body", "malformed JSON"),
    (b"[" * 100_000, "body", "malformed JSON"),  # nested too deep for Python's parser
    (b"[1, 2]", "body", "JSON object"),
    (json.dumps({"before": "", "after": ""}).encode(), "instruction", "missing"),
    (json.dumps({"instruction": "  ", "before": "", "after": ""}).encode(), "instruction", "non-empty"),
    (json.dumps({"instruction": "open", "before": "%%%", "after": ""}).encode(), "before", "base64"),
    (json.dumps({"instruction": "open", "before": base64.b64encode(b"GIF89a-no").decode(), "after": "x"}).encode(),
     "before", "not a readable image"),
    (json.dumps({"instruction": "open", "before": 3, "after": "x"}).encode(), "before", "base64 text"),
])
def test_bad_requests_are_4xx_naming_the_field(server, body, field, words):
    status, reply, _ = call(server, "/v1/predict", raw=body)
    assert 400 <= status < 500, reply
    assert reply["error"]["field"] == field and words in reply["error"]["message"]


def test_corrupt_and_oversized_images(server, test_episode):
    e = test_episode
    good = b64(e.before)
    truncated = b64(e.after.read_bytes()[: e.after.stat().st_size // 2])
    status, reply, _ = call(server, "/v1/predict", {"instruction": e.instruction, "before": good, "after": truncated})
    assert status == 422 and reply["error"]["field"] == "after"
    bomb = b64(png(np.zeros((1200, 1200, 3), np.uint8)))  # 1.44 MP over the 1 MP limit, a small file
    status, reply, _ = call(server, "/v1/predict", {"instruction": e.instruction, "before": good, "after": bomb})
    assert status == 422 and "pixel limit" in reply["error"]["message"]
    huge = {"instruction": e.instruction, "before": good, "after": "A" * (1024 * 1024 + 10)}
    status, reply, _ = call(server, "/v1/predict", huge)
    assert status == 413 and reply["error"]["field"] == "body"
    assert call(server, "/v1/predict", raw=b"x", ctype="text/plain")[0] == 415
    assert call(server, "/v1/nothing")[0] == 404


def test_past_the_in_flight_limit_a_busy_503(server, test_episode):
    """Three requests stuck sending their bodies hold every slot: the next one is told to retry."""
    host, port = server.removeprefix("http://").split(":")
    held = []
    for _ in range(3):
        s = socket.create_connection((host, int(port)))
        s.sendall(f"POST /v1/predict HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                  "Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{".encode())
        held.append(s)
    time.sleep(0.5)
    try:
        status, reply, headers = call(server, "/v1/predict", {"instruction": "x"})
        assert status == 503 and headers["Retry-After"] == "1" and "busy" in reply["error"]["message"]
    finally:
        for s in held:
            s.close()
    time.sleep(0.5)
    assert call(server, "/v1/predict", {"instruction": "x"})[0] == 422  # free again (and the field is missing)


# -- streams ------------------------------------------------------------------------------------

def test_stream_over_http_equals_in_process(client, local, trained_run):
    from conftest import make_images

    rng = np.random.default_rng(5)
    before, after = make_images(rng, True)
    frames = [before, before, after, after, after]
    here = local.stream("open the drawer", before)
    with client.stream("open the drawer", before) as remote:
        assert remote.confirm == here.confirm and remote.threshold == here.threshold
        for f in frames:
            assert remote.push(f) == pytest.approx(here.push(f), abs=1e-5)
            assert remote.alarm == here.alarm
        assert remote.first_success_frame == here.first_success_frame
        assert remote.last["index"] == len(frames) - 1
        closed = remote.close()
    assert closed["frames"] == len(frames)
    with pytest.raises(SpomError, match="unknown, closed or expired"):
        remote.push(after)


def test_stream_cap_and_expiry(server, client, test_episode):
    e = test_episode
    a, b = client.stream(e.instruction, e.before), client.stream(e.instruction, e.before, confirm=3)
    assert b.confirm == 3
    status, reply, headers = call(server, "/v1/streams", {"instruction": e.instruction, "before": b64(e.before)})
    assert status == 429 and int(headers["Retry-After"]) > 0 and "streams are open" in reply["error"]["message"]
    metrics = urllib.request.urlopen(urllib.request.Request(server + "/metrics", headers={
        "Authorization": f"Bearer {KEY}"})).read().decode()
    assert "spom_open_streams 2.0" in metrics
    b.close()
    a.push(e.after)
    time.sleep(5)  # past the 4 s idle limit
    with pytest.raises(SpomError, match="unknown, closed or expired"):
        a.push(e.after)
    status, reply, _ = call(server, "/v1/streams", {"instruction": e.instruction, "before": b64(e.before),
                                                    "confirm": 0})
    assert status == 422 and reply["error"]["field"] == "confirm"


def test_metrics_count_requests_errors_and_latency(server, client, test_episode):
    e = test_episode
    client.predict(e.instruction, e.before, e.after)
    call(server, "/v1/predict", raw=b"{bad")
    text = urllib.request.urlopen(urllib.request.Request(server + "/metrics", headers={
        "Authorization": f"Bearer {KEY}"})).read().decode()
    assert 'spom_requests_total{endpoint="/v1/predict",status="200"}' in text
    assert 'spom_requests_total{endpoint="/v1/predict",status="400"}' in text
    assert 'spom_request_errors_total{endpoint="/v1/predict"}' in text
    assert 'spom_request_latency_seconds_bucket{endpoint="/v1/predict",le="0.5"}' in text
    assert "spom_batch_size_count" in text and "spom_open_streams" in text


def test_the_retry_loop_example_runs_against_the_server(server, synthetic_dataset):
    from pathlib import Path

    example = Path(__file__).parent.parent / "examples" / "retry_loop.py"
    r = subprocess.run([sys.executable, str(example), "--url", server, "--data", str(synthetic_dataset),
                        "--task", "drawer-open", "--tries", "3"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "SPOM_API_KEY": KEY})
    lines = r.stdout.splitlines()
    assert r.returncode in (0, 1), r.stderr
    assert lines[0].startswith("attempt 1: '") and (" -> failure" in lines[0] or " -> success" in lines[0])
    # it stops at the first success, or gives up after 3 attempts
    assert (r.returncode == 0) == ("-> success" in lines[-1]) and len(lines) <= 4


# -- the process ---------------------------------------------------------------------------------

def test_sigterm_finishes_the_request_in_flight(trained_run, test_episode):
    proc, url = start_server(trained_run / "checkpoint")
    e = test_episode
    body = json.dumps({"instruction": e.instruction, "before": b64(e.before), "after": b64(e.after)}).encode()
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=60)
    s.sendall(f"POST /v1/predict HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\nConnection: close\r\n"
              f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode() + body[:50])
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)  # while the request is still arriving
    time.sleep(0.5)
    s.sendall(body[50:])
    reply = b""
    while chunk := s.recv(65536):
        reply += chunk
    s.close()
    assert reply.startswith(b"HTTP/1.1 200"), reply[:200]
    assert "p_success" in json.loads(reply.split(b"\r\n\r\n", 1)[1])
    assert proc.wait(timeout=60) == -signal.SIGTERM
    assert "Finished server process" in proc.stdout.read()


def test_serve_refuses_an_unset_key_variable(trained_run):
    r = subprocess.run([sys.executable, "-m", "spom.cli", "serve", "--checkpoint", str(trained_run / "checkpoint"),
                        "--api-key-env", "SPOM_SURELY_UNSET_VARIABLE"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "SPOM_SURELY_UNSET_VARIABLE" in r.stderr and "Traceback" not in r.stderr
