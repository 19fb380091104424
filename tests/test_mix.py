"""spom data mix: datasets of several platforms as one, and a platform held out whole."""

import json

import pytest
from conftest import run, tiny_preset, write_synthetic

from spom.data import read_dataset
from spom.data.layout import DatasetWriter
from spom.data.mix import mix_datasets
from spom.errors import SpomError


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    a = write_synthetic(root / "a", counts=(("train", 12), ("valid", 4), ("test", 4)), frames=True, source="sim-a")
    b = write_synthetic(root / "b", counts=(("train", 12), ("valid", 4), ("test", 6)), seed=1, source="sim-b")
    with DatasetWriter(b) as w:  # a held-out-camera copy and an extra-camera one, as the builders write them
        ep = read_dataset(b).split("test")[0]
        w.write(f"{ep.id}-heldout", "test-camera", ep.instruction, ep.before, ep.after, ep.label,
                {**ep.extra, "of_episode": ep.id})
        ep = read_dataset(b).split("train")[0]
        w.write(f"{ep.id}-top", "train", ep.instruction, ep.before, ep.after, ep.label, {**ep.extra, "of_episode": ep.id})
    return a, b


def files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_mix_keeps_every_episode_with_its_platform(sources, tmp_path):
    a, b = sources
    out = mix_datasets([a, b], tmp_path / "mix", progress=False)
    mixed = read_dataset(out, strict=True)
    for src, tag in ((a, "sim-a"), (b, "sim-b")):
        for ep in read_dataset(src).all_episodes():
            m = next(e for e in mixed.split(ep.split) if e.id == f"{tag}-{ep.id}")
            assert (m.instruction, m.label, m.task, m.failure_mode) == (ep.instruction, ep.label, ep.task,
                                                                          ep.failure_mode)
            assert m.extra["platform"] == tag and m.extra["mixed_from"] == ep.id
            assert m.before.read_bytes() == ep.before.read_bytes() and len(m.frames) == len(ep.frames)
    copy = mixed.split("test-camera")[0]
    assert copy.extra["of_episode"] == copy.id.removesuffix("-heldout")  # renamed with its episode
    card = json.loads((out / "card.json").read_text())
    assert card["platforms"] == {"sim-a": 20, "sim-b": 24}
    assert [s["platform"] for s in card["build"]["sources"]] == ["sim-a", "sim-b"]
    before = files(out)
    assert mix_datasets([a, b], out, progress=False) == out and files(out) == before  # a rerun changes nothing


def test_a_held_out_platform_is_each_of_its_rollouts_once(sources, tmp_path):
    a, b = sources
    out = mix_datasets([a, b], tmp_path / "mix", test_platform="sim-b", progress=False)
    mixed = read_dataset(out, strict=True)
    held = mixed.split("test-platform")
    src = read_dataset(b)
    rollouts = [e.id for s in ("train", "valid", "test") for e in src.split(s) if "of_episode" not in e.extra]
    assert len(rollouts) == 22 and sorted(e.extra["mixed_from"] for e in held) == sorted(rollouts)
    trained_on = {e.extra["platform"] for s in ("train", "valid", "test") for e in mixed.split(s)}
    assert trained_on == {"sim-a"} and not mixed.splits.get("test-camera")  # its camera copies left out
    assert json.loads((out / "card.json").read_text())["build"]["test_platform"] == "sim-b"


def test_training_on_a_mix_reports_the_held_out_platform_per_platform(sources, tmp_path):
    from spom.experiment import train_run

    a, b = sources
    out = mix_datasets([a, b], tmp_path / "mix", test_platform="sim-b", progress=False)
    summary = train_run(read_dataset(out), tmp_path / "run", tiny_preset(epochs=1), cache_dir=tmp_path / "c",
                        progress=False)
    held = summary["models"]["contrastive"]["held_out"]["test-platform"]
    assert held["n"] == 22 and set(held["per_platform"]) == {"sim-b"}
    report = json.loads((tmp_path / "run" / "train_report.json").read_text())
    assert report["models"]["contrastive"]["held_out"]["test-platform"]["n"] == 22


def test_a_changed_source_or_other_options_are_refused(sources, tmp_path):
    a, b = sources
    out = mix_datasets([a, b], tmp_path / "mix", progress=False)
    with pytest.raises(SpomError, match="holds a mix of other datasets"):
        mix_datasets([a, b], out, test_platform="sim-a", progress=False)
    c = write_synthetic(tmp_path / "c", counts=(("train", 4), ("test", 2)), source="sim-c")
    with pytest.raises(SpomError, match="holds a mix of other datasets"):
        mix_datasets([a, c], out, progress=False)


@pytest.mark.parametrize("case, bad", [("one", "at least two"), ("twice", "given twice"),
                                       ("unknown", "--test-platform sim-x: no source"),
                                       ("inside", "inside the source dataset"),
                                       ("same", "nothing is left to train on")])
def test_bad_mixes_are_named_and_write_nothing(sources, tmp_path, case, bad):
    a, b = sources
    out = tmp_path / "mix"
    args = {"one": ([a], {}), "twice": ([a, a], {}), "unknown": ([a, b], {"test_platform": "sim-x"}),
            "inside": ([a, b], {}), "same": ([a, write_synthetic(tmp_path / "a2", counts=(("test", 2),),
                                                                 source="sim-a")], {"test_platform": "sim-a"})}
    srcs, kw = args[case]
    if case == "inside":
        out = a / "mix"
    with pytest.raises(SpomError, match=bad):
        mix_datasets(srcs, out, progress=False, **kw)
    assert not out.exists()


def test_cli_mixes_and_names_a_malformed_source(sources, tmp_path, capsys):
    a, b = sources
    code, out, _ = run(capsys, "data", "mix", a, b, "--out", tmp_path / "mix", "--test-platform", "sim-a")
    assert code == 0 and "card.json" in out
    assert len(read_dataset(tmp_path / "mix").split("test-platform")) == 20
    broken = write_synthetic(tmp_path / "broken", counts=(("train", 3),), source="sim-c")
    next((broken / "train").iterdir()).joinpath("0.jpg").write_bytes(b"not a jpeg")
    code, _, err = run(capsys, "data", "mix", a, broken, "--out", tmp_path / "mix2")
    assert code != 0 and len(err.strip().splitlines()) == 1 and "broken" in err and "unreadable image" in err
    assert not (tmp_path / "mix2").exists()


def test_a_mix_whose_source_grew_is_written_anew_where_the_caller_owns_it(tmp_path):
    """The demo's folder: a source that gained a split since (a newer spom's held-out sentences)
    is mixed again rather than refused; the mix then holds the new split."""
    a = write_synthetic(tmp_path / "a", counts=(("train", 8), ("valid", 4), ("test", 4)), source="sim-a")
    b = write_synthetic(tmp_path / "b", counts=(("train", 8), ("valid", 4), ("test", 4)), seed=1, source="sim-b")
    out = mix_datasets([a, b], tmp_path / "mix", link=True, progress=False)
    with DatasetWriter(a) as w:
        ep = read_dataset(a).split("test")[0]
        w.write(f"{ep.id}-paraphrase", "test-paraphrase", "say it otherwise", ep.before, ep.after, ep.label,
                {**ep.extra, "of_episode": ep.id})
    with pytest.raises(SpomError, match="holds a mix of other datasets"):
        mix_datasets([a, b], out, link=True, progress=False)
    mixed = read_dataset(mix_datasets([a, b], out, link=True, progress=False, replace_stale=True), strict=True)
    assert [e.instruction for e in mixed.split("test-paraphrase")] == ["say it otherwise"]
    assert len(mixed.all_episodes()) == len(read_dataset(a).all_episodes()) + len(read_dataset(b).all_episodes())
