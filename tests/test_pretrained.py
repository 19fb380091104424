"""The model saves itself and loads back: from a folder (old format too), from the Hugging Face
hub cache, and pushed to a Hub (a small Hub-compatible server on 127.0.0.1)."""

import base64
import json
import os
import shutil
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

import spom
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.model import LambdaRepformer

LEGACY = Path(__file__).parent / "data" / "legacy"


@pytest.mark.parametrize("name", ["frozen", "narratives"])
def test_checkpoints_saved_before_the_redesign_load_and_predict_the_same(name):
    pred = spom.load(LEGACY / name)
    assert pred.config["format_version"] == 1
    for row in json.loads((LEGACY / f"{name}-expected.json").read_text()):
        p = pred.predict(row["instruction"], LEGACY / row["before"], LEGACY / row["after"],
                         row["narrative_before"], row["narrative_after"])
        assert p == pytest.approx(row["p_success"], abs=1e-5)
    # its token layout is read from the shapes it stored, in their order
    assert [s.key for s in pred.model.layout.image] == list(pred.config["image_shapes"])


def test_save_pretrained_writes_config_weights_and_a_model_card(trained_run, tmp_path):
    ck = trained_run / "checkpoint"
    assert sorted(p.name for p in ck.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    card = (ck / "README.md").read_text()
    config = json.loads((ck / "config.json").read_text())
    assert card.startswith("---\nlibrary_name: spom\nlicense: mit\n")
    assert "| SR | efficientnet-lite0-stage3:pooled, efficientnet-lite0-stage3:grid |" in card
    assert f"| accuracy | {config['metrics']['test']['accuracy']:.4f} |" in card
    assert config["format_version"] == 2 and config["layout"]["image"][0]["slot"] == "sr"
    model = LambdaRepformer.from_pretrained(ck)
    assert "## Operating points (chosen on validation)" in card and "| precision:0.95 |" in card
    meta = ("backbones", "dataset", "temperature", "validation", "operating_points", "metrics")
    again = model.save_pretrained(tmp_path / "again", config["preset"], {k: config[k] for k in meta})
    assert (again / "model.safetensors").read_bytes() == (ck / "model.safetensors").read_bytes()
    assert json.loads((again / "config.json").read_text())["layout"] == config["layout"]


def _hub_cache(root: Path, repo_id: str, files: dict[str, bytes], revision="0" * 40) -> Path:
    """The hub cache as huggingface_hub lays it out: models--user--name/{refs/main,snapshots/<rev>/}."""
    repo = root / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(revision)
    snap = repo / "snapshots" / revision
    snap.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (snap / name).write_bytes(data)
    return snap


def _spom(args, env_extra, timeout=300):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", **env_extra}
    return subprocess.run([sys.executable, "-m", "spom.cli", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_load_by_hub_repo_id_from_the_hub_cache_offline(trained_run, synthetic_dataset, tmp_path):
    ck = trained_run / "checkpoint"
    _hub_cache(tmp_path / "hub", "someone/spom-demo", {f.name: f.read_bytes() for f in ck.iterdir()})
    ep = read_dataset(synthetic_dataset).split("test")[1]
    args = ["--instruction", ep.instruction, "--before", str(ep.before), "--after", str(ep.after), "--json"]
    r = _spom(["predict", "--checkpoint", "someone/spom-demo", *args], {"HF_HUB_CACHE": str(tmp_path / "hub")})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["p_success"] == pytest.approx(spom.load(ck).predict(ep.instruction, ep.before, ep.after),
                                                              abs=1e-6)
    r = _spom(["predict", "--checkpoint", "someone/not-there", *args], {"HF_HUB_CACHE": str(tmp_path / "hub")})
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert r.stderr.startswith("spom: error: someone/not-there: checkpoint not found") and "offline" in r.stderr


def test_a_missing_local_folder_is_not_mistaken_for_a_download():
    with pytest.raises(SpomError, match="checkpoint not found"):
        spom.load("/no/such/run")


class _Hub(BaseHTTPRequestHandler):
    """What `HfApi.create_repo` + `upload_folder` call: repo creation, the README metadata check,
    preupload (every file a regular upload) and the commit (NDJSON with base64 file contents)."""

    repos: dict = {}

    def log_message(self, *args):
        pass

    def _reply(self, obj, status=200):
        body = json.dumps(obj).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_POST(self):
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        parts = self.path.split("?")[0].strip("/").split("/")
        if parts[:3] == ["api", "repos", "create"]:
            req = json.loads(body)
            repo = f"{req['organization']}/{req['name']}"
            self.repos.setdefault(repo, {})
            return self._reply({"url": f"http://{self.headers['Host']}/{repo}", "name": repo})
        if parts[:2] == ["api", "validate-yaml"]:
            return self._reply({"errors": [], "warnings": []})
        if parts[:2] == ["api", "models"] and parts[4] == "preupload":
            files = json.loads(body)["files"]
            return self._reply({"files": [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False}
                                          for f in files]})
        if parts[:2] == ["api", "models"] and parts[4] == "commit":
            repo = f"{parts[2]}/{parts[3]}"
            for line in body.decode().splitlines():
                item = json.loads(line)
                if item["key"] == "file":
                    self.repos[repo][item["value"]["path"]] = base64.b64decode(item["value"]["content"])
            return self._reply({"commitUrl": f"http://{self.headers['Host']}/{repo}/commit/" + "1" * 40,
                                "commitOid": "1" * 40})
        self._reply({"error": f"not served here: {self.path}"}, 404)


def test_push_uploads_the_checkpoint_and_card_and_it_loads_back(trained_run, synthetic_dataset, tmp_path):
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hub)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        endpoint = f"http://127.0.0.1:{server.server_port}"
        legacy = tmp_path / "legacy"
        shutil.copytree(LEGACY / "frozen", legacy)
        env = {"HF_HUB_OFFLINE": "0", "HF_ENDPOINT": endpoint, "HF_TOKEN": "hf_test", "HF_HOME": str(tmp_path / "hf")}
        r = _spom(["push", "--checkpoint", str(trained_run), "--repo", "someone/spom-demo"], env)
        assert r.returncode == 0, r.stderr
        assert "pushed" in r.stdout and "someone/spom-demo" in r.stdout
        r = _spom(["push", "--checkpoint", str(legacy), "--repo", "someone/old"], env)
        assert r.returncode == 0, r.stderr
    finally:
        server.shutdown()
    ck = trained_run / "checkpoint"
    uploaded = _Hub.repos["someone/spom-demo"]
    assert uploaded == {f.name: f.read_bytes() for f in ck.iterdir()}
    old = _Hub.repos["someone/old"]  # a format-1 checkpoint gets a generated card on the way
    assert old["README.md"].decode().startswith("---\nlibrary_name: spom") and not (legacy / "README.md").exists()
    _hub_cache(tmp_path / "hub", "someone/spom-demo", uploaded)
    ep = read_dataset(synthetic_dataset).split("test")[0]
    r = _spom(["predict", "--checkpoint", "someone/spom-demo", "--instruction", ep.instruction, "--before",
               str(ep.before), "--after", str(ep.after)], {"HF_HUB_CACHE": str(tmp_path / "hub")})
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) == pytest.approx(spom.load(ck).predict(ep.instruction, ep.before, ep.after), abs=1e-4)


def test_push_refuses_a_bad_repo_id_in_one_line(trained_run, capsys):
    from spom.cli import main

    assert main(["push", "--checkpoint", str(trained_run), "--repo", "not a repo"]) == 2
    assert capsys.readouterr().err == "spom: error: --repo 'not a repo': expected a Hugging Face repo id 'user/name'\n"
