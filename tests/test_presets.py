"""Presets: the built-in names, TOML preset files (`--preset PATH`), the slot ablations, and a
paper-shaped run (SR + AR + NR + language, all from tiny saved models) through `spom train` and
`spom predict`."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.presets import Preset, ablate, get_preset, preset_names
from conftest import run


def test_paper_preset_is_the_published_configuration():
    p = get_preset("paper")
    rep = p.representation
    assert rep.sr == ["vit-b16-in21k:cls", "dinov2-large:cls", "clip-rn101:grid"] and rep.grid_pool == 1
    assert rep.ar == ["clip-rn101:pooled"]
    assert rep.narrator == "hf:Salesforce/instructblip-vicuna-7b"
    assert rep.nr == ["openai-embed:text-embedding-3-large:pooled", "bert-base-uncased@128:pooler"]
    assert rep.language == ["clip-rn101-text:pooled", "openai-embed:text-embedding-ada-002:pooled",
                            "bert-base-uncased:pooler"]
    # 201 tokens an image: ViT, DINOv2, 196 grid, CLIP pooled, two NR embeddings
    assert len(rep.sr) - 1 + 196 + len(rep.ar) + len(rep.nr) == 201
    d, t = p.decoder, p.train
    assert (d.d_model, d.n_heads, d.enc_layers, d.dec_layers, d.ff, d.dropout) == (512, 8, 4, 4, 2048, 0.4)
    assert (t.optimizer, t.lr, t.weight_decay, t.batch_size, t.epochs) == ("adam", 1e-6, 0.1, 32, 150)
    assert Preset.from_dict(json.loads(json.dumps(p.to_dict()))) == p  # as a checkpoint stores it


def test_builtin_presets_load():
    names = preset_names()
    assert names[:2] == ["offline", "paper"] and {"paper-offline", "dinov2-small-siglip"} <= set(names)
    for name in names:
        assert get_preset(name).name == name
    small = get_preset("dinov2-small-siglip")
    assert small.decoder == get_preset("offline").decoder  # base = "offline"
    assert small.representation.ar == ["hf-siglip:google/siglip-base-patch16-224:pooled"]
    paper_offline = get_preset("paper-offline").representation
    assert paper_offline.sr == ["efficientnet-lite0:pooled", "efficientnet-lite0:grid"] and paper_offline.grid_pool == 1
    assert paper_offline.language == get_preset("offline").representation.language


def test_new_camera_preset_trains_on_stage_3s_4x4_grid_without_the_pooled_vector(synthetic_dataset, tmp_path, capsys):
    offline, new_camera = get_preset("offline"), get_preset("offline-new-camera")
    assert new_camera.decoder == offline.decoder and new_camera.train == offline.train  # only what the image gives
    code, out, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "run", "--cache",
                         tmp_path / "cache", "--preset", "offline-new-camera", "--epochs", "1")
    assert code == 0, err
    assert '"SR": ["efficientnet-lite0-stage3:grid"]' in out  # what the model really used, said so
    layout = json.loads((tmp_path / "run/checkpoint/config.json").read_text())["layout"]
    assert [(s["source"], s["tokens"], s["dim"]) for s in layout["image"]] == \
        [("efficientnet-lite0-stage3:grid", 16, 40)]  # 28×28×40 pooled 7×7: 4×4 tokens, no 1280-d vector


def test_preset_file_overrides_its_base_and_resolves_relative_paths(tmp_path):
    f = tmp_path / "presets" / "mine.toml"
    f.parent.mkdir()
    f.write_text('base = "offline"\n[representation]\nsr = ["hf-vit:./models/vit:cls", "efficientnet-lite0:grid"]\n'
                 "ar = []\n[decoder]\nd_model = 64\n[train]\nlr = 1\nepochs = 2\n")
    p = get_preset(str(f))
    assert p.name == "mine"
    assert p.representation.sr == [f"hf-vit:{tmp_path / 'presets' / 'models' / 'vit'}:cls", "efficientnet-lite0:grid"]
    assert p.representation.language == get_preset("offline").representation.language  # from the base
    assert p.decoder.d_model == 64 and p.decoder.n_heads == get_preset("offline").decoder.n_heads
    assert p.train.lr == 1.0 and isinstance(p.train.lr, float) and p.train.epochs == 2
    # "the paper, but SR + AR and a smaller decoder", written as a file
    f.write_text('base = "paper"\n[representation]\nnr = []\n[decoder]\nenc_layers = 2\n')
    q = get_preset(str(f))
    assert q.representation.sr == get_preset("paper").representation.sr and q.representation.nr == []
    assert q.decoder.enc_layers == 2 and q.decoder.d_model == 512 and q.train.lr == 1e-6


@pytest.mark.parametrize("text,message", [
    ('[decoder]\nwings = 2\n', "unknown field 'decoder.wings'"),
    ('colour = "red"\n', "unknown field 'colour'"),
    ('[train]\nlr = "fast"\n', "field 'train.lr' must be a number"),
    ('[train]\nepochs = 2.5\n', "field 'train.epochs' must be an integer"),
    ('[representation]\nsr = ["vit-b16-in21k"]\n', "field 'representation.sr' must be a list of"),
    ('[decoder]\nvariant = "fancy"\n', "field 'decoder.variant' must be one of"),
    ('base = "huge"\n', "field 'base' must name a built-in preset"),
    ('[decoder\nd_model = 3\n', "invalid TOML"),
    # values checked by the config dataclasses themselves
    ('[decoder]\nn_heads = 3\n', "field 'decoder.n_heads' must divide d_model (128) (got 3)"),
    ('[decoder]\ndropout = 1.5\n', "field 'decoder.dropout' must be a number in [0, 1)"),
    ('[decoder]\nd_model = 0\n', "field 'decoder.d_model' must be an integer of at least 1"),
    ('[train]\noptimizer = "sgd"\n', "field 'train.optimizer' must be one of adam, adamw (got 'sgd')"),
    ('[train]\nepochs = 0\n', "field 'train.epochs' must be an integer of at least 1"),
    ('[train]\nbatch_size = 1\n', "field 'train.batch_size' must be an integer of at least 2"),
    ('[train]\nlr = nan\n', "field 'train.lr' must be a positive number"),
    ('[train]\nswap_augment = 2.0\n', "field 'train.swap_augment' must be a number in [0, 1)"),
    ('[representation]\ngrid_pool = 0\n', "field 'representation.grid_pool' must be an integer of at least 1"),
    ('[representation]\nsr = ["a:cls", "a:cls"]\n', "field 'representation.sr' lists a source twice"),
])
def test_bad_preset_file_is_one_line_naming_field_and_file(text, message, tmp_path, synthetic_dataset, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "r", "--preset", f)
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"spom: error: preset file {f}: ")
    assert message in err
    assert not (tmp_path / "r").exists()


def test_every_builtin_preset_is_a_toml_file_and_offline_is_the_dataclass_defaults():
    from importlib import resources

    files = sorted(f.name for f in (resources.files("spom") / "presets").iterdir() if f.name.endswith(".toml"))
    assert files == sorted(f"{n}.toml" for n in preset_names())
    assert get_preset("offline") == Preset()  # the file spells out the defaults; they cannot drift apart
    for name in preset_names():  # a preset written out as a file reads back the same
        p = get_preset(name)
        assert get_preset(str(_written(p))) == p


def _written(preset):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / f"{preset.name}.toml"
    path.write_text(preset.to_toml())
    return path


def test_set_changes_any_field_and_the_old_flags_are_aliases(synthetic_dataset, tmp_path, capsys):
    from spom.presets import apply_settings

    p = apply_settings(get_preset("offline"), ["decoder.d_model=64", "train.lr=1e-3", "decoder.attention=self",
                                               'representation.sr=["efficientnet-lite0:grid"]', "train.unfreeze=[]"])
    assert (p.decoder.d_model, p.train.lr, p.decoder.attention, p.representation.sr) == \
        (64, 1e-3, "self", ["efficientnet-lite0:grid"])
    assert p.decoder.n_heads == 4 and p.train.epochs == 60  # the rest from the preset
    code, out, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "run", "--cache",
                         tmp_path / "cache", "--set", "decoder.d_model=32", "--set", "decoder.n_heads=2",
                         "--set", "decoder.ff=64", "--set", "train.batch_size=8", "--epochs", "1",
                         "--attention", "self")
    assert code == 0, err
    d = json.loads((tmp_path / "run/checkpoint/config.json").read_text())["preset"]
    assert (d["decoder"]["d_model"], d["decoder"]["attention"], d["train"]["epochs"]) == (32, "self", 1)


@pytest.mark.parametrize("argv,message", [
    (["--set", "decoder.n_heads=3"], "--set: field 'decoder.n_heads' must divide d_model (128) (got 3)"),
    (["--set", "decoder.wings=2"], "--set: unknown field 'decoder.wings'"),
    (["--set", "model.d=2"], "--set 'model.d=2': unknown section 'model' (known: representation, decoder, train)"),
    (["--set", "d_model=2"], "--set 'd_model=2': expected section.field=value"),
    (["--set", "train.lr=fast"], "--set: field 'train.lr' must be a number (got 'fast')"),
    (["--epochs", "0"], "--epochs: field 'train.epochs' must be an integer of at least 1 (got 0)"),
])
def test_bad_set_is_one_line_exit_2(argv, message, synthetic_dataset, tmp_path, capsys):
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "r", *argv)
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "r").exists()


def test_missing_preset_file(tmp_path, synthetic_dataset, capsys):
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "r",
                       "--preset", tmp_path / "nope.toml")
    assert code == 2 and "nope.toml: no such file" in err and err.count("\n") == 1


def test_ablations_keep_chosen_slots_and_sr_sources():
    p = get_preset("paper")
    sr_ar = ablate(p, slots=["sr", "ar"])
    assert sr_ar.representation.nr == [] and sr_ar.representation.ar == p.representation.ar
    assert sr_ar.name == "paper[slots=sr,ar]"
    two = ablate(p, sr=["clip-rn101:grid", "vit-b16-in21k:cls"])
    assert two.representation.sr == ["clip-rn101:grid", "vit-b16-in21k:cls"] and two.representation.nr == p.representation.nr
    assert ablate(p, slots=["ar"]).representation.sr == []
    for kwargs, message in [({"slots": ["sr", "xr"]}, "unknown slot 'xr'"),
                            ({"slots": ["ar"], "sr": ["clip-rn101:grid"]}, "not among --slots"),
                            ({"sr": ["clip-rn101"]}, "--sr"),
                            ({"slots": ["nr"]}, None)]:
        if message is None:  # NR alone is a valid ablation (the paper's "NR" row)
            assert ablate(p, **kwargs).representation.sr == []
            continue
        with pytest.raises(SpomError, match=message):
            ablate(p, **kwargs)
    no_nr = Preset("x", dataclasses.replace(p.representation, nr=[]))
    with pytest.raises(SpomError, match="no SR, AR or NR source left"):
        ablate(no_nr, slots=["nr"])


# ---- a paper-shaped run from tiny models -------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_paper(tmp_path_factory):
    """A preset file naming tiny ViT + CLIP ResNet (SR: CLS + layer3 grid; AR: pooled), BERT
    pooler on narratives (NR) and CLIP text + BERT pooler on instructions, like presets/paper.toml."""
    from conftest import write_synthetic
    from test_text_encoders import make_tiny_bert
    from tiny_models import make_vit, save_clip_resnet

    root = tmp_path_factory.mktemp("tiny-paper")
    make_vit(root / "models" / "vit")
    save_clip_resnet(root / "models" / "rn")
    make_tiny_bert(root / "models" / "bert")
    (root / "tiny.toml").write_text("""
name = "tiny-paper"
[representation]
sr = ["hf-vit:./models/vit:cls", "clip-rn:./models/rn:grid"]
ar = ["clip-rn:./models/rn:pooled"]
nr = ["hf-text:./models/bert@32:pooler"]
language = ["clip-rn-text:./models/rn:pooled", "hf-text:./models/bert:pooler"]
grid_pool = 1
[decoder]
d_model = 32
n_heads = 2
enc_layers = 1
dec_layers = 1
ff = 64
dropout = 0.1
head_hidden = 16
[train]
epochs = 2
batch_size = 8
optimizer = "adamw"
lr = 1e-3
weight_decay = 0.01
""")
    data = write_synthetic(root / "data", counts=(("train", 16), ("valid", 8), ("test", 8)), narratives=True)
    return root, data


def test_tiny_paper_preset_trains_and_predicts_from_the_cli(tiny_paper, capsys):
    root, data = tiny_paper
    rn = root / "models" / "rn"
    code, out, err = run(capsys, "train", "--data", data, "--out", root / "run", "--preset", root / "tiny.toml",
                         "--cache", root / "cache")
    assert code == 0, err
    used = json.loads(out.split("representations used: ")[1].splitlines()[0])
    assert used == {"SR": [f"hf-vit:{root / 'models' / 'vit'}:cls", f"clip-rn:{rn}:grid"], "AR": [f"clip-rn:{rn}:pooled"],
                    "NR": [f"hf-text:{root / 'models' / 'bert'}@32:pooler"],
                    "language": [f"clip-rn-text:{rn}:pooled", f"hf-text:{root / 'models' / 'bert'}:pooler"]}
    cfg = json.loads((root / "run" / "checkpoint" / "config.json").read_text())
    assert cfg["preset"]["name"] == "tiny-paper" and cfg["representations"] == used
    grid = next(s for s in cfg["layout"]["image"] if s["source"] == f"clip-rn:{rn}:grid")
    assert (grid["tokens"], grid["dim"]) == (16, 128)  # the 4×4 layer3 grid, unpooled
    ep = read_dataset(data).split("test")[1]
    code, out, err = run(capsys, "predict", "--checkpoint", root / "run", "--instruction", ep.instruction,
                         "--before", ep.before, "--after", ep.after, "--json",
                         "--narrative-before", ep.extra["narrative_before"], "--narrative-after", ep.extra["narrative_after"])
    assert code == 0, err
    pred = json.loads(out)
    assert 0 <= pred["p_success"] <= 1 and pred["representations"] == used

    # The paper's ablation switches: SR + AR only, and one SR backbone; the checkpoint says so.
    code, out, err = run(capsys, "train", "--data", data, "--out", root / "ablated", "--preset", root / "tiny.toml",
                         "--cache", root / "cache", "--slots", "sr,ar", "--sr", f"clip-rn:{rn}:grid", "--epochs", "1")
    assert code == 0, err
    cfg = json.loads((root / "ablated" / "checkpoint" / "config.json").read_text())
    assert cfg["representations"]["SR"] == [f"clip-rn:{rn}:grid"] and cfg["representations"]["NR"] == []
    assert cfg["representations"]["AR"] == used["AR"] and cfg["preset"]["name"].startswith("tiny-paper[slots=sr,ar;")


def test_paper_preset_without_weights_is_one_line_exit_2(synthetic_dataset, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "empty"), "CLIP_CACHE": str(tmp_path / "none")}
    r = subprocess.run([sys.executable, "-m", "spom.cli", "train", "--data", str(synthetic_dataset), "--out",
                        str(tmp_path / "r"), "--preset", "paper", "--cache", str(tmp_path / "c")],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert r.stderr.startswith("spom: error: ViT model 'google/vit-base-patch16-224-in21k' could not be loaded")
    assert "HF_HOME" in r.stderr and "local folder" in r.stderr


def test_train_help_names_every_builtin_preset(capsys):
    from spom.cli import main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = "".join(capsys.readouterr().out.split())  # wherever argparse wraps the lines
    for name in preset_names():
        assert name in text
