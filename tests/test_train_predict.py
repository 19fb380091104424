import json

import numpy as np
import pytest
from PIL import Image

import spom
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.model import LambdaRepformer


def test_run_folder_holds_selected_checkpoint_and_seed_summary(trained_run):
    summary = json.loads((trained_run / "train_report.json").read_text())
    m = summary["models"]["contrastive"]
    assert summary["seeds"] == [0, 1] and m["test_accuracy"]["n"] == 2
    best = max(m["runs"], key=lambda r: r["valid_accuracy"])
    assert m["selected_seed"] == best["seed"]
    assert (trained_run / "checkpoint/model.safetensors").read_bytes() == \
        (trained_run / f"seed{best['seed']}/checkpoint/model.safetensors").read_bytes()
    cfg = json.loads((trained_run / "checkpoint/config.json").read_text())
    for key in ("preset", "backbones", "dataset", "representations", "temperature", "layout"):
        assert key in cfg
    assert cfg["representations"]["NR"] == []  # the synthetic data carries no narratives
    assert len(cfg["dataset"]["fingerprint"]) == 16


def test_model_learns_the_synthetic_rule(trained_run, synthetic_dataset):
    pred = spom.load(trained_run)
    eps = read_dataset(synthetic_dataset).split("test")
    probs = pred.predict_episodes(eps, progress=False)
    assert ((probs >= 0.5) == np.array([e.label for e in eps])).mean() >= 0.75


def test_predict_accepts_paths_pil_and_arrays_alike(trained_run, synthetic_dataset):
    pred = spom.load(trained_run / "checkpoint" / "config.json")
    ep = read_dataset(synthetic_dataset).split("test")[1]
    p_path = pred.predict(ep.instruction, ep.before, ep.after)
    p_pil = pred.predict(ep.instruction, Image.open(ep.before), Image.open(ep.after))
    p_arr = pred.predict(ep.instruction, np.asarray(Image.open(ep.before)), np.asarray(Image.open(ep.after)))
    assert 0.0 <= p_path <= 1.0 and p_path == pytest.approx(p_pil, abs=1e-6) == pytest.approx(p_arr, abs=1e-6)
    gray = np.asarray(Image.open(ep.before).convert("L"))
    rgba = np.asarray(Image.open(ep.after).convert("RGBA").resize((97, 31)))
    assert 0.0 <= pred.predict(ep.instruction, gray, rgba) <= 1.0
    with pytest.raises(SpomError, match="empty or whitespace"):
        pred.predict("   ", ep.before, ep.after)


def test_checkpoint_from_other_version_or_incomplete(trained_run, tmp_path):
    import shutil

    bad = tmp_path / "ck"
    shutil.copytree(trained_run / "checkpoint", bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["format_version"] = 99
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(SpomError, match="format version 99"):
        LambdaRepformer.from_pretrained(bad)
    cfg["format_version"] = 2
    cfg["backbones"]["efficientnet-lite0"] = "efficientnet-lite0/other-preprocessing"
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(SpomError, match="trained with backbone 'efficientnet-lite0/other"):
        spom.load(bad)
    (bad / "model.safetensors").unlink()
    with pytest.raises(SpomError, match="model.safetensors: missing checkpoint file"):
        LambdaRepformer.from_pretrained(bad)
    with pytest.raises(SpomError, match="checkpoint not found"):
        LambdaRepformer.from_pretrained(tmp_path / "nothing")


def test_swap_candidates_prefer_nearest_other_task_instruction():
    import torch

    from spom.representation import TokenLayout
    from spom.representation.assemble import FeatureTable
    from spom.train import swap_candidates

    vecs = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.95, 0.05]])[:, None, :]
    # instructions: 0 "open the drawer", 1 "close the drawer", 2 "press the button", 3 paraphrase of 0
    table = FeatureTable({}, {}, {"t:pooled": vecs}, torch.ones(4, 1, dtype=torch.bool),
                         ["o", "c", "b", "o2"], torch.tensor([0, 3, 1, 2]), torch.tensor([1, 1, 1, 1]),
                         TokenLayout.from_shapes({}, {"t:pooled": (1, 2)}))
    cands = swap_candidates(table, ["open", "open", "close", "button"], k=2)
    assert cands[0] == [1, 2] and cands[1] == [1, 2]  # never the task's own paraphrase (3 or 0)
    assert cands[2][0] == 3  # nearest instruction of another task first


def test_narratives_in_the_data_fill_the_nr_slot(tmp_path):
    from conftest import tiny_preset, write_synthetic
    from spom.experiment import train_run

    data = write_synthetic(tmp_path / "nr", counts=(("train", 12), ("valid", 6)), narratives=True)
    summary = train_run(read_dataset(data), tmp_path / "run", tiny_preset(epochs=1), cache_dir=tmp_path / "c",
                        progress=False)
    assert summary["representations"]["NR"] == ["minilm-l6:pooled"]
    pred = spom.load(tmp_path / "run")
    assert pred.representations["NR"] == ["minilm-l6:pooled"]
    ep = read_dataset(data).split("valid")[0]
    p = pred.predict(ep.instruction, ep.before, ep.after, narrative_before="in the image, a drawer.",
                     narrative_after="in the image, the top is bright white.")
    assert 0.0 <= p <= 1.0
    with pytest.raises(SpomError, match="narrative"):
        pred.predict(ep.instruction, ep.before, ep.after)


def test_instruction_sensitivity_in_train_and_eval_reports(trained_run, synthetic_dataset, tmp_path, capsys):
    """A model that reads the instruction loses P(success) when a success is asked with the other
    task's instruction; the instruction-only variant cannot tell which image, the after-only
    one ignores nothing, and a model blind to the instruction scores exactly 0."""
    import json

    import torch

    from conftest import run
    from spom.data.layout import read_dataset
    from spom.evaluate import instruction_sensitivity
    from spom.predict import Predictor

    report = json.loads((trained_run / "train_report.json").read_text())
    sens = report["models"]["contrastive"]["selected_test"]["instruction_sensitivity"]
    assert sens["n"] == sum(e.label for e in read_dataset(synthetic_dataset).split("test"))
    assert 0 <= sens["flip_rate"] <= 1 and -1 <= sens["mean_drop"] <= 1
    assert set(report["models"]["contrastive"]["test_instruction_sensitivity"]) == {"mean_drop", "flip_rate"}
    code, out, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset,
                         "--cache", tmp_path / "cache", "--report", tmp_path / "r.json")
    assert code == 0, err
    assert "instruction sensitivity: P(success) drops by" in out
    evaluated = json.loads((tmp_path / "r.json").read_text())["instruction_sensitivity"]
    assert evaluated["n"] == sens["n"]
    # the same model with every instruction's tokens zeroed (and unmasked): blind to the instruction
    pred = Predictor.load(trained_run / "checkpoint", device="cpu")
    episodes = read_dataset(synthetic_dataset).split("test")
    table = pred.episode_table(episodes, progress=False)
    for k in table.texts:
        table.texts[k] = torch.zeros_like(table.texts[k])
    table.text_mask = torch.ones_like(table.text_mask)
    blind = pred.instruction_sensitivity(table, episodes)
    assert blind["mean_drop"] == 0.0 and blind["flip_rate"] == float(
        (pred.probs(table)[[i for i, e in enumerate(episodes) if e.label]] < pred.threshold).mean())
    unlabelled = instruction_sensitivity(pred.model, dataclasses_replace_labels(table), [None] * len(episodes),
                                         1.0, 0.5)
    assert unlabelled["n"] == 0 and unlabelled["reason"] == "no labels"


def dataclasses_replace_labels(table):
    import dataclasses

    return dataclasses.replace(table, labels=None)



def _grounded_dataset(root, paraphrased: bool = False):
    """Two tasks whose successes look different (the top or the bottom half lights up), so an
    episode's instruction decides its label; failures leave the image unchanged, and half the
    validation successes are asked with the other task's instruction (label failure).
    paraphrased: each task said in two sentences, and a quarter of all successes swapped."""
    import numpy as np

    from spom.data.layout import DatasetWriter

    rng = np.random.default_rng(int(paraphrased))
    sentences = {"drawer-open": ("open the drawer", "pull the drawer out")[:1 + paraphrased],
                 "drawer-close": ("close the drawer", "push the drawer in")[:1 + paraphrased]}
    with DatasetWriter(root) as w:
        for n in range(64):
            task = list(sentences)[n % 2]
            success = n % 3 != 2
            before = rng.integers(0, 120, (48, 48, 3), dtype=np.uint8)
            after = before.copy()
            if success:
                after[:24 if task == "drawer-open" else 48][24 if task == "drawer-close" else 0:] = 255
            swap = success and (n % 8 < 2 if paraphrased else n >= 48 and n % 4 < 2)
            said = sentences[list(sentences)[(n + swap) % 2]]
            w.write(f"episode{n}", "train" if n < 48 else "valid", said[(n // 2) % len(said)], before, after,
                    success and not swap, {"task": task, "failure_mode": "instruction_swap" if swap else
                                           None if success else "early_stop"})
    return read_dataset(root)


def test_the_grounding_objective_pairs_true_successes_with_swapped_instructions(tmp_path):
    """Each success left true comes again with one of its swap candidates, and training on the
    hinge tells more of the swapped instructions apart than the cross-entropy alone."""
    import dataclasses

    import numpy as np
    import torch

    from conftest import tiny_preset
    from spom.experiment import load_tables, resolve_representation
    from spom.train import epoch_batches, fit, predict_logits, swap_candidates

    ds = _grounded_dataset(tmp_path / "data")
    preset = resolve_representation(tiny_preset(epochs=10), ds)
    tables, _, _ = load_tables(ds, preset, tmp_path / "cache", progress=False)
    train, valid = tables["train"], tables["valid"]
    tasks = [e.task for e in ds.split("train")]
    candidates = swap_candidates(train, tasks)
    on, off = preset.train, dataclasses.replace(preset.train, grounding_margin=0.0)  # the offline default: on
    assert on.grounding_margin == 1.0
    for (idx, instr), target, pairs, grounded in epoch_batches(train, on, np.random.default_rng(0), candidates):
        n = len(target)
        assert grounded == len(pairs)  # no paraphrase asks without paraphrase_weight
        assert len(idx) == n and len(instr) == n + len(pairs) and bool((target[pairs] == 1).all())
        assert all(int(instr[n + k]) in candidates[int(idx[p])] for k, p in enumerate(pairs))

    def swapped_validation_accuracy(cfg):  # on the validation successes asked with the other instruction
        model, _ = fit(preset.decoder, cfg, train, valid, tasks, progress=False)
        rows = torch.tensor([i for i, e in enumerate(ds.split("valid")) if e.failure_mode == "instruction_swap"])
        return float((predict_logits(model, valid, rows=rows).argmax(1) == 0).float().mean())

    assert swapped_validation_accuracy(on) > swapped_validation_accuracy(off)
    with pytest.raises(SpomError, match="train.grounding_margin"):
        dataclasses.replace(preset.train, grounding_margin=-1.0)


def test_paraphrase_consistency_asks_again_in_another_sentence_and_pulls_the_answers_together(tmp_path):
    """train.paraphrase_weight: a sample asked in one of its task's sentences comes again in the
    other (never a swap: no other task's sentence), and training with the term brings a sample's
    success margins under its task's two sentences closer than training without it."""
    import dataclasses

    import numpy as np
    import torch

    from conftest import tiny_preset
    from spom.experiment import load_tables, resolve_representation
    from spom.distributed import Group
    from spom.train import epoch_batches, fit, paraphrase_candidates, predict_logits, success_margin, swap_candidates

    ds = _grounded_dataset(tmp_path / "data", paraphrased=True)
    preset = resolve_representation(tiny_preset(epochs=12), ds)
    tables, _, _ = load_tables(ds, preset, tmp_path / "cache", progress=False)
    train, valid = tables["train"], tables["valid"]
    episodes = ds.split("train")
    tasks = [e.task for e in episodes]
    paraphrases = paraphrase_candidates(train, tasks)
    sentences = {t: {train.instructions[int(train.instr_idx[i])] for i, e in enumerate(episodes)
                     if e.task == t and e.label} for t in set(tasks)}
    for e, own, other in zip(episodes, train.instr_idx.tolist(), paraphrases):
        if e.failure_mode == "instruction_swap":  # asked in the other task's words: nothing to agree with
            assert other == []
        else:
            assert {train.instructions[j] for j in other} == sentences[e.task] - {train.instructions[own]} and other
    cfg = dataclasses.replace(preset.train, paraphrase_weight=1.0)
    candidates = swap_candidates(train, tasks)
    for (idx, instr), target, asked, grounded in epoch_batches(train, cfg, np.random.default_rng(0), candidates,
                                                               paraphrases):
        n, para = len(target), asked[grounded:]
        assert len(instr) == n + len(asked) and len(para) > 0
        assert all(int(instr[n + grounded + k]) in paraphrases[int(idx[p])] for k, p in enumerate(para))

    # each valid episode of a task asked in both of that task's training sentences
    sentence_of = {s: i for i, s in enumerate(valid.instructions)}
    both = {t: sorted(v) for t, v in sentences.items()}
    rows, first, second = [], [], []
    for i, e in enumerate(ds.split("valid")):
        a, b = both[e.task]
        if a in sentence_of and b in sentence_of:
            rows.append(i), first.append(sentence_of[a]), second.append(sentence_of[b])
    assert rows
    rows, first, second = torch.tensor(rows), torch.tensor(first), torch.tensor(second)

    def disagreement(weight):
        model, _ = fit(preset.decoder, dataclasses.replace(cfg, paraphrase_weight=weight), train, valid, tasks,
                       progress=False)
        margin = [success_margin(predict_logits(model, valid, rows=rows, instr=instr)) for instr in (first, second)]
        return float((margin[0] - margin[1]).abs().mean())

    assert disagreement(1.0) < disagreement(0.0)
    with pytest.raises(SpomError, match="train.paraphrase_weight"):
        dataclasses.replace(preset.train, paraphrase_weight=-0.5)
    with pytest.raises(SpomError, match="train.paraphrase_weight: not with several processes"):
        fit(preset.decoder, cfg, train, valid, tasks, progress=False, group=Group(0, 2, torch.device("cpu")))


def test_cosine_schedule_takes_the_learning_rate_down_to_zero_over_the_run(tmp_path):
    """train.schedule "cosine": each epoch ends at a lower learning rate, the last near 0;
    "constant" keeps the configured one."""
    import dataclasses

    from conftest import tiny_preset
    from spom.experiment import load_tables, resolve_representation
    from spom.train import fit

    ds = _grounded_dataset(tmp_path / "data")
    preset = resolve_representation(tiny_preset(epochs=3), ds)
    tables, _, _ = load_tables(ds, preset, tmp_path / "cache", progress=False)

    def epoch_lrs(schedule):
        records = []
        fit(preset.decoder, dataclasses.replace(preset.train, schedule=schedule), tables["train"], tables["valid"],
            [e.task for e in ds.split("train")], progress=False, on_epoch=records.append)
        return [r["lr"] for r in records]

    lr = preset.train.lr
    assert epoch_lrs("constant") == [lr] * 3
    cosine = epoch_lrs("cosine")
    assert lr > cosine[0] > cosine[1] > cosine[2] and cosine[2] < 0.1 * lr
    with pytest.raises(SpomError, match="train.schedule"):
        dataclasses.replace(preset.train, schedule="linear")


def test_compare_pairs_two_sets_of_checkpoints_seed_by_seed(trained_run, synthetic_dataset, tmp_path, capsys):
    """spom compare's accuracies are spom eval's, and its McNemar counts the episodes one side
    gets right and the other wrong."""
    import json

    from conftest import run

    a, b = trained_run / "seed0" / "checkpoint", trained_run / "seed1" / "checkpoint"
    code, out, err = run(capsys, "compare", "--a", a, "--b", b, "--data", synthetic_dataset, "--splits", "test,valid",
                         "--report", tmp_path / "cmp.json", "--cache", tmp_path / "c")
    assert code == 0, err
    report = json.loads((tmp_path / "cmp.json").read_text())
    for split in ("test", "valid"):
        entry = report["splits"][split]
        for side, ck in (("a", a), ("b", b)):
            assert run(capsys, "eval", "--checkpoint", ck, "--data", synthetic_dataset, "--split", split,
                       "--report", tmp_path / f"{side}{split}.json", "--cache", tmp_path / "c")[0] == 0
            single = json.loads((tmp_path / f"{side}{split}.json").read_text())
            assert entry[side]["accuracy"]["mean"] == pytest.approx(single["accuracy"])
        m = entry["mcnemar"]
        assert entry["a"]["accuracy"]["mean"] - entry["b"]["accuracy"]["mean"] == \
            pytest.approx((m["only_a_correct"] - m["only_b_correct"]) / entry["n"])
        assert f"{split}, {entry['n']} episodes" in out
        assert entry["seeds"]["welch_p_value"] is None and "Welch p = –" in out  # one seed a side
    code, _, err = run(capsys, "compare", "--a", a, b, "--b", b, "--data", synthetic_dataset, "--report", tmp_path / "x.json")
    assert code == 2 and "paired seed by seed" in err and not (tmp_path / "x.json").exists()
    code, _, err = run(capsys, "compare", "--a", a, "--b", b, "--data", synthetic_dataset, "--splits", "test-task",
                       "--report", tmp_path / "x.json")
    assert code == 2 and "test-task" in err
