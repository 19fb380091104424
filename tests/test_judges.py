"""MLLM judges (spom.baselines) end to end against a real HTTP server on 127.0.0.1 speaking the
OpenAI and Gemini wire formats (fake_api.py), and a tiny random local InstructBLIP through hf:.

The scripted server "sees" like a perfect model: a success turns the after image's top half white
(conftest.write_synthetic), so its answer can be right or wrong on purpose."""

import io
import json
import math

import numpy as np
import pytest
from PIL import Image

from conftest import run, write_synthetic
from fake_api import Answer, FakeAPI, Rule, asks_logprobs, images_of, turns_of
from spom.apiclient import RetryPolicy
from spom.baselines import Judge, evaluate_judge, judge_report
from spom.baselines.cache import JudgementCache
from spom.baselines.conversation import SideBySide
from spom.baselines.parse import parse_answer, p_true
from spom.baselines.prompts import (GEMINI_FEW_SHOT_PROMPT, GEMINI_PROMPT, GPT4V_FEW_SHOT_PROMPT, GPT4V_PROMPT,
                                    INSTRUCTBLIP_PROMPT)
from spom.data.layout import read_dataset

FAST = RetryPolicy(attempts=3, backoff_s=0.01, max_wait_s=0.05, timeout_s=5.0)


@pytest.fixture
def api():
    with FakeAPI() as server:
        yield server


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # 12 training episodes (8 successes, 4 failures), 6 test episodes (4 successes, 2 failures)
    return write_synthetic(tmp_path_factory.mktemp("judges") / "data", counts=(("train", 12), ("test", 6)))


def _array(png_or_jpeg: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png_or_jpeg)).convert("RGB")).astype(float)


def sees_success(req) -> bool:
    """What a perfect model would say about the request's query (its last image, or the right
    half of a side-by-side pair): is the after image's top half white?"""
    img = _array(images_of(req)[-1])
    h, w = img.shape[:2]
    if w >= 2 * h:
        img = img[:, w // 2:]
    return img[: h // 2].mean() > 200


def by_after_image(ds, answers: dict):
    """A scripted server answering per test episode (keyed by episode id), else as a perfect model."""
    after = {e.after.read_bytes(): answers[e.id] for e in ds.split("test") if e.id in answers}

    def answer(req):
        last = images_of(req)[-1]
        return after.get(last, "True" if sees_success(req) else "False.")
    return answer


def judge_cli(capsys, data, tmp_path, *args, report="r.json"):
    return run(capsys, "judge", "--data", data, "--cache", tmp_path / "cache", "--report", tmp_path / report, *args)


def test_zero_shot_openai_end_to_end(api, data, tmp_path, capsys):
    api.answers = lambda req: "True" if sees_success(req) else "False."
    code, out, err = judge_cli(capsys, data, tmp_path, "--judge", "openai:gpt-4o", "--base-url", api.url)
    assert code == 0, err
    ds = read_dataset(data)
    test = ds.split("test")
    assert len(api.requests) == len(test)
    for req in api.requests:  # one user turn: the verbatim prompt, then before and after
        assert req.path == "/v1/chat/completions" and "authorization" not in req.headers  # a local server: no key
        assert req.body["temperature"] == 0 and req.body["logprobs"] is True and req.body["top_logprobs"] == 5
        ((role, parts),) = turns_of(req)
        ep = next(e for e in test if e.after.read_bytes() == parts[2])
        assert role == "user" and parts == [GPT4V_PROMPT.replace("{instruction}", ep.instruction),
                                            ep.before.read_bytes(), ep.after.read_bytes()]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["accuracy"] == 1.0 and report["n"] == 6 and report["auroc"] == 1.0
    assert report["judge"]["backend"] == "openai:gpt-4o" and report["judge"]["style"] == "gpt4v"
    assert report["judge"]["shots"] == 0 and report["judge"]["prompt"] == GPT4V_PROMPT
    assert report["unparseable"] == 0 and report["abstention_rate"] == 0.0 and report["accuracy_answered"] == 1.0
    assert report["auroc_from"].startswith("hard answers")  # the server sent no log-probabilities
    assert set(report["per_failure_mode"]) == {"success", "early_stop", "instruction_swap"} and report["per_task"]
    preds = {p["episode"]: p for p in report["predictions"]}
    assert [preds[e.id]["answer"] for e in test] == ["True" if e.label else "False." for e in test]
    assert all(preds[e.id]["p_success"] == float(e.label) for e in test)
    assert (tmp_path / "r_confusion.png").is_file() and (tmp_path / "r_reliability.png").is_file()
    assert "accuracy 1.0000" in out and "6 asked, 0 cached, 0 failed" in out


def test_few_shot_gemini_shows_six_training_examples_then_the_query(api, data, tmp_path, capsys):
    api.answers = lambda req: "true" if sees_success(req) else "false"
    code, _, err = judge_cli(capsys, data, tmp_path, "--judge", "gemini:gemini-1.5-pro", "--base-url", api.url,
                             "--shots", "6", "--seed", "3")
    assert code == 0, err
    ds = read_dataset(data)
    train = {e.id: e for e in ds.split("train")}
    report = json.loads((tmp_path / "r.json").read_text())
    examples = [train[x["episode"]] for x in report["judge"]["examples"]]
    assert sorted(e.label for e in examples) == [False] * 3 + [True] * 3
    assert report["judge"]["prompt"] == GEMINI_FEW_SHOT_PROMPT and report["judge"]["seed"] == 3
    assert len(api.requests) == 6
    for req in api.requests:
        assert req.path == "/v1beta/models/gemini-1.5-pro:generateContent"
        assert req.body["generationConfig"] == {"temperature": 0, "maxOutputTokens": 256, "responseLogprobs": True,
                                                "logprobs": 5}
        turns = turns_of(req)
        assert [r for r, _ in turns] == ["user", "model"] * 6 + ["user"]
        assert len(images_of(req)) == 14  # 6 example pairs and the query's pair
        for i, ex in enumerate(examples):
            head = [GEMINI_FEW_SHOT_PROMPT] if i == 0 else []
            assert turns[2 * i][1] == head + [f"Instruction: '{ex.instruction}'", ex.before.read_bytes(),
                                              ex.after.read_bytes()]
            assert turns[2 * i + 1][1] == ["true" if ex.label else "false"]
        query = turns[-1][1]
        ep = next(e for e in ds.split("test") if e.after.read_bytes() == query[2])
        assert query == [f"Instruction: '{ep.instruction}'", ep.before.read_bytes(), ep.after.read_bytes()]
    assert report["accuracy"] == 1.0
    # Another model, the same seed: the same examples (drawn once, the same for every model).
    code, _, _ = judge_cli(capsys, data, tmp_path, "--judge", "openai:gpt-4o", "--base-url", api.url,
                           "--shots", "6", "--seed", "3", report="g.json")
    other = json.loads((tmp_path / "g.json").read_text())
    assert code == 0 and other["judge"]["examples"] == report["judge"]["examples"]
    ((_, first), *_rest) = turns_of(api.requests[-1])
    assert first[0] == GPT4V_FEW_SHOT_PROMPT and [r for r, _ in turns_of(api.requests[-1])][:2] == ["user", "assistant"]


def test_zero_shot_gemini_and_instructblip_prompts(api, data, tmp_path):
    ds = read_dataset(data)
    ep = ds.split("test")[1]
    api.answers = lambda req: "success" if sees_success(req) else "failure"
    judge = Judge.create("gemini:gemini-1.5-pro", base_url=api.url, policy=FAST)
    run_ = evaluate_judge(judge, [ep], cache=None, progress=False)
    ((role, parts),) = turns_of(api.requests[-1])
    assert parts == [GEMINI_PROMPT.replace("{instruction}", ep.instruction), ep.before.read_bytes(),
                     ep.after.read_bytes()] and run_.decisions == [True]
    # The InstructBLIP style over an API: one image, before | after side by side, sent as PNG.
    judge = Judge.create("openai:m", style="instructblip", base_url=api.url, policy=FAST)
    run_ = evaluate_judge(judge, [ep], progress=False)
    ((_, parts),) = turns_of(api.requests[-1])
    assert parts[0] == INSTRUCTBLIP_PROMPT.replace("{instruction}", ep.instruction) and len(parts) == 2
    pair = _array(parts[1])
    before, after = _array(ep.before.read_bytes()), _array(ep.after.read_bytes())
    assert pair.shape == (48, 96, 3) and np.array_equal(pair, np.concatenate([before, after], axis=1))
    assert run_.decisions == [True] and run_.judge["images"].startswith("before | after")


def test_side_by_side_scales_the_after_image_to_the_before_height(tmp_path):
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(tmp_path / "b.png")
    Image.fromarray(np.full((40, 40, 3), 255, np.uint8)).save(tmp_path / "a.png")
    pair = SideBySide(tmp_path / "b.png", tmp_path / "a.png").render()
    assert pair.shape == (20, 50, 3) and pair[:, :30].max() == 0 and pair[:, 30:].min() == 255


@pytest.mark.parametrize("text, kind", [
    ("True", "success"), ("false.", "failure"), ("**True**", "success"), ("Answer: false.", "failure"),
    ("The robot succeeded. **True**", "success"), ("not successful", "failure"),
    ("The task was not completed successfully.", "failure"), ("The robot did not fail.", "success"),
    ("It isn't a failure.", "success"), ("It hasn\u2019t succeeded", "failure"), ("Yes, the drawer is open.", "success"),
    ("No.", "failure"), ("FAILURE", "failure"), ("'success'", "success"), ("`false`", "failure"),
    ("Success!", "success"), ("Unsuccessful.", "failure"), ("The robot failed to open the drawer", "failure"),
    ("Based on the images, the answer is: False", "failure"), ("True or false: true", "success"),
    ("Answer with true/false: FALSE", "failure"), ("It is hard to tell, but I would say true.", "success"),
    ("true.\n\nExplanation: the drawer was not opened successfully", "success"),
    ("I cannot determine whether the robot succeeded.", "refusal"),
    ("I'm sorry, but I can't help with that.", "refusal"), ("The answer is neither true nor false.", "unparseable"),
    ("The image is blurry.", "unparseable"), ("", "unparseable"), ("'true' or 'false'", "unparseable"),
])
def test_answer_parsing(text, kind):
    v = parse_answer(text)
    assert v.kind == kind and v.label == {"success": True, "failure": False}.get(kind)


def test_refusals_and_unparseable_answers_are_counted_and_scored_wrong(api, data, tmp_path, capsys):
    ds = read_dataset(data)
    test = ds.split("test")  # labels: F T T F T T
    api.answers = by_after_image(ds, {test[0].id: Answer(refusal="I can't help with that request."),
                                      test[1].id: "The image is blurry.",
                                      test[2].id: "I cannot determine whether the robot succeeded."})
    code, out, err = judge_cli(capsys, data, tmp_path, "--judge", "openai:m", "--base-url", api.url)
    assert code == 0, err
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["unparseable"] == 3 and r["abstentions"] == {"refusal": 2, "unparseable": 1, "error": 0}
    assert r["accuracy"] == 0.5 and r["accuracy_answered"] == 1.0 and r["abstention_rate"] == 0.5
    assert r["n_answered"] == 3 and r["confusion"] == {"tp": 2, "fp": 1, "tn": 1, "fn": 2}  # all 3 counted wrong
    preds = [p for p in r["predictions"]]
    assert [p["verdict"] for p in preds] == ["refusal", "unparseable", "refusal", "failure", "success", "success"]
    assert preds[0]["answer"] == "I can't help with that request." and [p["p_success"] for p in preds[:3]] == [0.5] * 3
    # AUROC from P(success) with 0.5 for abstentions: successes 0.5, 0.5, 1, 1 against failures 0.5, 0
    assert r["auroc"] == pytest.approx((1.5 + 1.5 + 2 + 2) / 8)
    assert "abstentions 3 (50.0%: 2 refusals, 1 unparseable, 0 failed calls)" in out
    # Gemini: a blocked prompt is a refusal too.
    api.answers = lambda req: Answer(refusal="SAFETY")
    run_ = evaluate_judge(Judge.create("gemini:g", base_url=api.url, policy=FAST), test[:1], progress=False)
    assert run_.verdicts[0].kind == "refusal" and run_.answers == ["prompt blocked (SAFETY)"]


def _tokens(p_true_: float, prefix=("Answer", ":")):
    """Prose, then the decisive token with its alternatives (the true mass split over variants)."""
    lead = [[(t, 0.0)] for t in prefix]
    word = [(" True", math.log(p_true_ * 0.7)), (" False", math.log(1 - p_true_)), (" true", math.log(p_true_ * 0.3))]
    if p_true_ < 0.5:
        word = [word[1], word[0], word[2]]  # the chosen token comes first
    return lead + [word, [(".", 0.0)]]


@pytest.mark.parametrize("family", ["openai", "gemini"])
def test_logprobs_give_p_true_for_auroc(api, data, family):
    ds = read_dataset(data)
    test = ds.split("test")
    # Every answer is "True", but the model is surer on the successes: the hard answers cannot rank
    # the episodes (AUROC 0.5); P(true) ranks them perfectly.
    api.answers = lambda req: Answer(tokens=_tokens(0.9 if sees_success(req) else 0.6))
    judge = Judge.create(f"{family}:m", base_url=api.url, policy=FAST)
    r = judge_report(evaluate_judge(judge, test, progress=False))
    assert r["accuracy"] == pytest.approx(4 / 6) and r["auroc"] == 1.0
    assert r["auroc_from"].startswith("P(true) from the answers' log-probabilities")
    assert [p["p_success"] for p in r["predictions"]] == pytest.approx([0.6 if not e.label else 0.9 for e in test])
    assert all(p["p_from_logprobs"] and p["answer"] == "Answer: True." for p in r["predictions"])
    # Without log-probabilities asked for: the hard answers, and the report says so.
    judge = Judge.create(f"{family}:m", base_url=api.url, policy=FAST, logprobs=False)
    r = judge_report(evaluate_judge(judge, test, progress=False))
    assert not asks_logprobs(api.requests[-1]) and r["auroc"] == 0.5
    assert r["auroc_from"] == "hard answers (1 / 0, 0.5 for abstentions): log-probabilities not asked for"


def test_p_true_reads_the_decisive_token():
    text = "**False**"
    tokens = [["**", 0.0, []], ["False", math.log(0.8), [["False", math.log(0.8)], ["True", math.log(0.1)],
                                                         ["Yes", math.log(0.05)], ["Maybe", math.log(0.05)]]],
              ["**", 0.0, []]]
    assert p_true(text, parse_answer(text), tokens) == pytest.approx(0.15 / 0.95)
    # A negated answer's token is the word's probability, not the answer's: the hard answer counts.
    neg = [["not", 0.0, []], [" successful", math.log(0.9), []]]
    assert p_true("not successful", parse_answer("not successful"), neg) is None
    assert p_true("True", parse_answer("True"), None) is None


def test_a_server_that_rejects_logprobs_is_asked_without(api, data):
    test = read_dataset(data).split("test")
    api.script.append(Rule("400", times=-1, when=asks_logprobs, message="logprobs are not supported for this model"))
    api.answers = lambda req: "True" if sees_success(req) else "False"
    r = judge_report(evaluate_judge(Judge.create("openai:m", base_url=api.url, policy=FAST), test, workers=1,
                                    progress=False))
    assert r["accuracy"] == 1.0 and r["auroc_from"].startswith("hard answers")
    assert [asks_logprobs(q) for q in api.requests] == [True] + [False] * 6  # told once, for the run


def test_answers_are_cached_so_a_rerun_asks_nothing(api, data, tmp_path, capsys):
    api.answers = lambda req: "True" if sees_success(req) else "False"
    args = ["--judge", "openai:m", "--base-url", api.url, "--shots", "6"]
    assert judge_cli(capsys, data, tmp_path, *args)[0] == 0
    assert len(api.requests) == 6
    first = json.loads((tmp_path / "r.json").read_text())
    code, out, _ = judge_cli(capsys, data, tmp_path, *args, report="again.json")
    again = json.loads((tmp_path / "again.json").read_text())
    assert code == 0 and len(api.requests) == 6 and "0 asked, 6 cached, 0 failed" in out
    assert first.pop("requests") == {"asked": 6, "cached": 0, "failed": 0} and again.pop("requests")["cached"] == 6
    assert again == first
    # A corrupt entry is asked again; another seed (other examples) or style is another conversation.
    entries = sorted((tmp_path / "cache" / "judgements").rglob("*.json"))
    assert len(entries) == 6
    entries[0].write_text("{not json")
    assert judge_cli(capsys, data, tmp_path, *args)[0] == 0 and len(api.requests) == 7
    assert judge_cli(capsys, data, tmp_path, *args[:-2])[0] == 0 and len(api.requests) == 13  # zero-shot
    assert judge_cli(capsys, data, tmp_path, *args, "--seed", "1")[0] == 0 and len(api.requests) == 19


def test_failed_calls_are_retried_then_counted_not_fatal(api, data, tmp_path):
    ds = read_dataset(data)
    test = ds.split("test")
    api.answers = lambda req: "True" if sees_success(req) else "False"
    broken = test[1].after.read_bytes()
    api.script.append(Rule("500", times=1))  # retried: answered
    api.script.append(Rule("500", times=-1, when=lambda r: images_of(r)[-1] == broken))  # retries spent
    api.script.append(Rule("malformed", when=lambda r: images_of(r)[-1] == test[2].after.read_bytes()))
    cache = JudgementCache(tmp_path / "j")
    judge = Judge.create("openai:m", base_url=api.url, policy=FAST)
    run_ = evaluate_judge(judge, test, cache=cache, workers=1, progress=False)
    r = judge_report(run_)
    assert [p["verdict"] for p in r["predictions"]][1:3] == ["error", "error"]
    assert "failed after 3 attempts (HTTP 500" in r["predictions"][1]["error"]
    assert "malformed reply" in r["predictions"][2]["error"] and r["predictions"][1]["answer"] is None
    assert r["abstentions"]["error"] == 2 and r["accuracy"] == pytest.approx(4 / 6) and r["accuracy_answered"] == 1.0
    assert run_.counts == {"asked": 4, "cached": 0, "failed": 2}
    # Failures are not cached: the rerun asks those two again, and only those.
    n = len(api.requests)
    api.script.clear()
    again = evaluate_judge(judge, test, cache=cache, progress=False)
    assert len(api.requests) == n + 2 and again.counts == {"asked": 2, "cached": 4, "failed": 0}
    assert again.correct.all()


def test_a_fatal_error_stops_the_run_in_one_line_keeping_the_answers(api, data, tmp_path, capsys):
    test = read_dataset(data).split("test")
    api.answers = lambda req: "True" if sees_success(req) else "False"
    third = test[2].after.read_bytes()
    api.script.append(Rule("401", when=lambda r: images_of(r)[-1] == third))
    code, _, err = judge_cli(capsys, data, tmp_path, "--judge", "openai:m", "--base-url", api.url, "--workers", "1")
    lines = [ln for ln in err.strip().splitlines() if "spom:" in ln]
    assert code == 2 and len(lines) == 1 and "HTTP 401: Incorrect API key provided" in lines[0]
    assert not (tmp_path / "r.json").exists()
    code, out, _ = judge_cli(capsys, data, tmp_path, "--judge", "openai:m", "--base-url", api.url)
    assert code == 0 and "4 asked, 2 cached, 0 failed" in out


def test_cli_errors_are_one_line(api, data, tmp_path, capsys):
    only_test = write_synthetic(tmp_path / "hsr_like", counts=(("test", 6),))
    cases = [
        (["--judge", "openai:gpt-4o"], "judge openai:gpt-4o: no API key; set OPENAI_API_KEY, or --base-url / "
                                       "$OPENAI_BASE_URL for another OpenAI-compatible server"),
        (["--judge", "gemini:gemini-1.5-pro"], "judge gemini:gemini-1.5-pro: no API key; set GEMINI_API_KEY or "
                                               "GOOGLE_API_KEY"),
        (["--judge", "claude:x"], "expected openai:<model>, gemini:<model> or hf:<model id or folder>"),
        (["--judge", "openai:m", "--base-url", api.url, "--style", "gpt5"], "--style 'gpt5': expected one of "
                                                                           "instructblip, gemini, gpt4v"),
        (["--judge", "openai:m", "--base-url", api.url, "--shots", "3"], "--shots: 0 (zero-shot) or 6"),
        (["--judge", "openai:m", "--base-url", api.url, "--shots", "6", "--style", "instructblip"],
         "the paper ran the instructblip style zero-shot only"),
        (["--judge", "hf:some/vlm", "--style", "gemini"], "a local hf: model is shown one image, zero-shot"),
        (["--judge", "openai:m", "--base-url", api.url, "--shots", "6", "--split", "train"],
         "the examples would be drawn from the episodes judged"),
        (["--judge", "openai:m", "--base-url", api.url, "--split", "valid"], "no 'valid' split"),
        (["--judge", "openai:m", "--base-url", api.url, "--limit", "0"], "--limit: must be at least 1"),
    ]
    for args, needle in cases:
        code, _, err = judge_cli(capsys, data, tmp_path, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("spom: error: ") and needle in lines[0], err
    code, _, err = judge_cli(capsys, only_test, tmp_path, "--judge", "openai:m", "--base-url", api.url, "--shots", "6")
    assert code == 2 and "--shots 6: the examples come from a train split and" in err and "(found: test)" in err
    assert "give --shots-data DIR" in err
    code, _, err = run(capsys, "judge", "--data", data, "--judge", "openai:m", "--base-url", api.url,
                       "--report", data / "info.json")
    assert code == 2 and "would be inside the input folder" in err
    assert api.requests == [] and not (tmp_path / "r.json").exists()
    # The examples may come from another dataset's train split (an SP-HSR set has none).
    api.answers = lambda req: "True" if sees_success(req) else "False"
    code, _, err = judge_cli(capsys, only_test, tmp_path, "--judge", "openai:m", "--base-url", api.url, "--shots", "6",
                             "--shots-data", data)
    assert code == 0, err
    assert len(api.requests) == 6 and len(images_of(api.requests[0])) == 14


def test_a_tiny_local_instructblip_judges_one_side_by_side_image(data, tmp_path, capsys):
    from test_narrators import _tiny

    folder = _tiny("instructblip", tmp_path / "instructblip")
    code, out, err = judge_cli(capsys, data, tmp_path, "--judge", f"hf:{folder}", "--limit", "2", "--device", "cpu")
    assert code == 0, err
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["n"] == 2 and r["judge"]["style"] == "instructblip" and r["judge"]["prompt"] == INSTRUCTBLIP_PROMPT
    assert all(isinstance(p["answer"], str) for p in r["predictions"])  # a random model: any text, parsed or not
    assert r["n_answered"] + r["unparseable"] == 2 and r["auroc_from"].startswith("hard answers")
    # Cached: a new judge answers from the cache without loading the model.
    judge = Judge.create(f"hf:{folder}")
    again = evaluate_judge(judge, read_dataset(data).split("test")[:2], cache=JudgementCache(tmp_path / "cache" / "judgements"),
                           progress=False)
    assert again.counts == {"asked": 0, "cached": 2, "failed": 0} and judge.backend.narrator._model is None
    assert again.answers == [p["answer"] for p in r["predictions"]]


def test_an_unreachable_server_stops_the_run(data):
    from spom.apiclient import ApiError

    dead = FakeAPI()
    dead.server.server_close()  # a port nobody listens on
    judge = Judge.create("openai:m", base_url=dead.url, policy=FAST)
    with pytest.raises(ApiError, match=r"judge openai:m: .* \(cannot connect") as e:
        evaluate_judge(judge, read_dataset(data).split("test"), progress=False)
    assert e.value.fatal
