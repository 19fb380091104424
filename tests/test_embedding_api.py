"""Embedding APIs as text backbones, and the narrate → train → eval path end to end, against a
real local HTTP server speaking the OpenAI wire format. With every feature cached, nothing needs
a key or a server."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fake_api import EMBED_DIM, FakeAPI, Rule, embedding, image_of, prompt_of
from spom.backbones import create_backbone
from spom.cli import main
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.features.extract import encode_cached

MODEL = "fake-embed"  # a model whose size is learned from the reply


@pytest.fixture
def api(monkeypatch):
    with FakeAPI() as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.url)
        monkeypatch.setenv("OPENAI_API_KEY", "sk-embed")
        yield server


def _texts(n):
    return [f"in the image, object {i} is on the table." for i in range(n)]


def test_batched_requests_vectors_in_index_order(api, tmp_path):
    bb = create_backbone(f"openai-embed:{MODEL}")
    texts = _texts(70)
    rows = encode_cached(bb, texts, FeatureCache(tmp_path), batch_size=64, progress=False)
    assert [len(r.body["input"]) for r in api.requests] == [64, 6]
    req = api.requests[0]
    assert req.path == "/v1/embeddings" and req.headers["authorization"] == "Bearer sk-embed"
    assert req.body["model"] == MODEL and req.body["encoding_format"] == "float"
    assert bb.outputs == {"pooled": (1, EMBED_DIM)}
    for t, r in zip(texts, rows):  # the server lists data in reverse: order comes from "index"
        assert r["pooled"].shape == (1, EMBED_DIM)
        assert np.allclose(r["pooled"][0], embedding(t), atol=1e-3)


def test_id_names_the_model_not_the_server(api, monkeypatch):
    a = create_backbone("openai-embed:text-embedding-3-large")
    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")
    b = create_backbone("openai-embed:text-embedding-3-large")
    assert a.id == b.id == "openai-embed:text-embedding-3-large"
    assert a.outputs == {"pooled": (1, 3072)}
    monkeypatch.setenv("OPENAI_EMBED_BASE_URL", api.url)  # embeddings elsewhere than the narrator
    create_backbone(f"openai-embed:{MODEL}").encode(["x"])
    assert api.paths() == ["/v1/embeddings"]


def test_bad_replies_are_one_line_errors(api):
    with pytest.raises(SpomError, match="8 dimensions, expected 3072"):
        create_backbone("openai-embed:text-embedding-3-large").encode(_texts(2))
    bb = create_backbone(f"openai-embed:{MODEL}")
    api.script.append(Rule("malformed"))
    with pytest.raises(SpomError, match=r"openai-embed:fake-embed: malformed reply \(2 embeddings for 3 texts\)"):
        bb.encode(_texts(3))
    api.script.append(Rule("garbage"))
    with pytest.raises(SpomError, match="invalid JSON"):
        bb.encode(_texts(1))
    api.script.append(Rule("429", retry_after="0"))
    assert bb.encode(_texts(2))["pooled"].shape == (2, 1, EMBED_DIM)  # rate limit: retried


def test_everything_cached_needs_no_key_and_no_server(tmp_path, monkeypatch):
    texts = _texts(5)
    with FakeAPI() as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.url)
        monkeypatch.setenv("OPENAI_API_KEY", "sk-embed")
        first = encode_cached(create_backbone(f"openai-embed:{MODEL}"), texts, FeatureCache(tmp_path), progress=False)
    monkeypatch.delenv("OPENAI_API_KEY")
    monkeypatch.delenv("OPENAI_BASE_URL")  # the default would be api.openai.com, which needs a key
    cache = FeatureCache(tmp_path)
    again = encode_cached(create_backbone(f"openai-embed:{MODEL}"), texts, cache, progress=False)
    assert cache.stats == {"hits": 5, "misses": 0, "corrupt": 0, "reused": 0}
    assert all(np.array_equal(a["pooled"], b["pooled"]) for a, b in zip(first, again))
    with pytest.raises(SpomError, match="no API key; set OPENAI_EMBED_API_KEY or OPENAI_API_KEY"):
        encode_cached(create_backbone(f"openai-embed:{MODEL}"), ["an uncached text"], cache, progress=False)


def test_import_and_creation_open_no_connection_and_read_no_key():
    code = """
import socket
def refuse(*a, **k):
    raise AssertionError("a connection was attempted")
socket.socket.connect = refuse
socket.create_connection = refuse
import spom, spom.cli
from spom.backbones import create_backbone
from spom.narration import create_narrator
from spom.representation.pool import BackbonePool
from spom.representation import RepresentationConfig
bb = create_backbone("openai-embed:text-embedding-3-large")
rep = RepresentationConfig(sr=[], nr=["openai-embed:text-embedding-3-large:pooled"], language=[],
                           narrator="openai:gpt-4o")
assert BackbonePool(rep).ids()["openai-embed:text-embedding-3-large"] == bb.id
create_narrator("openai:gpt-4o"); create_narrator("gemini:gemini-2.5-flash")
print("ok")
"""
    env = {k: v for k, v in os.environ.items() if "API_KEY" not in k and "BASE_URL" not in k}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _api_preset(folder, name, narrator=None) -> str:
    from conftest import preset_file, tiny_preset

    p = tiny_preset(epochs=1)
    rep = dataclasses.replace(p.representation, nr=[f"openai-embed:{MODEL}:pooled"], narrator=narrator)
    return preset_file(folder, dataclasses.replace(p, name=name, representation=rep))


def test_narrate_then_train_then_eval_with_nothing_left_to_ask(tmp_path, capsys, monkeypatch):
    import spom
    from conftest import write_synthetic

    data = write_synthetic(tmp_path / "data", counts=(("train", 12), ("valid", 6), ("test", 4)))
    ep = read_dataset(data).split("train")[1]  # a success: its after image differs
    cache = tmp_path / "cache"
    with FakeAPI() as api:
        monkeypatch.setenv("OPENAI_API_KEY", "sk-e2e")
        monkeypatch.setenv("OPENAI_BASE_URL", api.url)
        bad = ep.before.read_bytes()
        api.script.append(Rule("malformed", times=-1, when=lambda r: image_of(r) == bad))
        code = main(["narrate", "--data", str(data), "--narrator", "openai:fake-vlm", "--base-url", api.url,
                     "--cache", str(cache)])
        out, err = capsys.readouterr()
        assert code == 0, err
        # 44 images, 36 distinct image+prompt pairs: a failure episode's after image is its before.
        assert "narrated 35, cached 0, failed 1" in out and "malformed reply" in err
        chats = [r for r in api.requests if r.path == "/v1/chat/completions"]
        assert len(chats) == 36 and all(r.headers["authorization"] == "Bearer sk-e2e" for r in chats)
        (asked,) = [r for r in chats if image_of(r) == bad]
        assert f"Sentence string: '{ep.instruction}'." in prompt_of(asked)
        info = json.loads((data / "info.json").read_text())
        e = info[ep.id]
        assert e["narrative_before"] is None and "malformed reply" in e["narrative_before_error"]
        assert e["narrative_after"].startswith("In the image") and e["narrator"] == "openai:fake-vlm@t0-new256"
        assert e["task"] and e["source"] == "synthetic" and "failure_mode" in e  # other fields kept
        assert sum(v["narrative_before"] is None for v in info.values()) == 1
        # Narrating again asks nothing.
        assert main(["narrate", "--data", str(data), "--narrator", "openai:fake-vlm", "--base-url", api.url,
                     "--cache", str(cache)]) == 0
        assert "narrated 0, cached 35, failed 1" in capsys.readouterr().out and len(api.requests) == 36

        code = main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--preset", _api_preset(tmp_path, "api-nr"),
                     "--cache", str(cache)])
        out, err = capsys.readouterr()
        assert code == 0, err
        assert "narratives: 1 of 44 images have none" in out
        assert f"openai-embed:{MODEL}:pooled" in out
        embeds = [r for r in api.requests if r.path == "/v1/embeddings"]
        assert embeds and sum(len(r.body["input"]) for r in embeds) == 35  # the missing one is not embedded
        assert len(api.requests) == 36 + len(embeds)  # training asked the narrator nothing

        # The same narrator configured in the representation: it finds every narrative in the
        # cache `spom narrate` filled, and at predict time narrates the images it is given.
        n = len(api.requests)
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "run-n"), "--preset", _api_preset(tmp_path, "api-narrator", narrator="openai:fake-vlm"),
                     "--cache", str(cache)])
        out, err = capsys.readouterr()
        assert code == 0, err
        assert '"narrator": "openai:fake-vlm"' in out and "narratives: 1 of 44 images have none" in out
        assert len(api.requests) == n  # nothing asked: narratives and their embeddings are cached
        pred = spom.load(tmp_path / "run-n")
        valid = read_dataset(data).split("valid")[1]  # a success: two different images
        assert 0.0 <= pred.predict(valid.instruction, valid.before, valid.after) <= 1.0
        paths = [r.path for r in api.requests[n:]]  # no cache at predict time: asked anew
        assert paths[:2] == ["/v1/chat/completions"] * 2 and set(paths[2:]) == {"/v1/embeddings"}
        # The narrator fails for both images: the prediction still comes, with narrative missing
        # (a fresh predictor: the NR size comes from the checkpoint, as nothing was embedded).
        api.script.append(Rule("malformed", times=-1, when=lambda r: r.path.endswith("/chat/completions")))
        n = len(api.requests)
        assert 0.0 <= spom.load(tmp_path / "run-n").predict(valid.instruction, valid.after, valid.before) <= 1.0
        assert [r.path for r in api.requests[n:]] == ["/v1/chat/completions"] * 2
    # Server gone, key gone: every feature is cached, so evaluating still works.
    monkeypatch.delenv("OPENAI_API_KEY")
    monkeypatch.setenv("OPENAI_BASE_URL", api.url)
    code = main(["eval", "--checkpoint", str(tmp_path / "run"), "--data", str(data), "--report",
                 str(tmp_path / "eval.json"), "--cache", str(cache)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["n"] == 4 and report["representations"]["NR"] == [f"openai-embed:{MODEL}:pooled"]


def test_narrative_missing_is_zero_nr_features_and_counted(api):
    from spom.data.episode import Episode
    from spom.representation import RepresentationConfig
    from spom.representation.assemble import build_features, episode_features
    from spom.representation.pool import BackbonePool

    src = f"openai-embed:{MODEL}:pooled"
    enc = BackbonePool(RepresentationConfig(sr=["efficientnet-lite0:pooled"], nr=[src], language=[src]))
    imgs = [np.full((16, 16, 3), v, np.uint8) for v in (10, 200)]
    t = build_features(enc, ["open the drawer"] * 2, imgs, imgs[::-1], [True, False],
                       [("in the image, a drawer.", None), (None, "in the image, an open drawer.")],
                       progress=False, missing_ok=True)
    assert t.narratives_missing == 2
    nr_b, nr_a = t.before[f"nr:{src}"], t.after[f"nr:{src}"]
    assert nr_b.shape == (2, 1, EMBED_DIM) and nr_b[0].any()
    assert not nr_b[1].any() and not nr_a[0].any()  # missing: zero vectors
    assert np.allclose(nr_b[0, 0].numpy(), embedding("in the image, a drawer."), atol=1e-3)
    with pytest.raises(SpomError, match="give narrative_before/narrative_after"):
        build_features(enc, ["x"], imgs[:1], imgs[:1], None, [(None, "y")], progress=False)
    eps = [Episode("episode7", "open it", imgs[0], imgs[1], True, extra={"narrative_before": "a"})]
    with pytest.raises(SpomError, match="episode7: no narrative_before / narrative_after.*spom narrate"):
        episode_features(enc, eps, progress=False)
