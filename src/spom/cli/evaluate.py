"""`spom eval`: a checkpoint on a dataset split, the report JSON with PNGs beside it."""

from __future__ import annotations

import json

from spom.cli.common import (at_least, cache_dir, checkpoint_inputs, dataset_args, features_in_arg,
                             operating_point_arg, output_file, read_data, refuse_overwriting_inputs, runtime_args)
from spom.errors import SpomError


def register(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    dataset_args(ev)
    ev.add_argument("--split", default="test", help="split to evaluate (default: %(default)s)")
    ev.add_argument("--report", required=True, help="JSON report path (PNGs are written next to it)")
    ev.add_argument("--no-labels", action="store_true", help="only predict; write p_success per episode")
    ev.add_argument("--video", action="store_true",
                    help="also run a stream over each episode's frames/ (alarm vs label, delay after "
                         "success_frame, false alarms): the report's `video` key")
    ev.add_argument("--confirm", type=int, default=None,
                    help="with --video: consecutive frames for the alarm (default: the checkpoint's "
                         "stream_confirm, else 2)")
    ev.add_argument("--sheet", action="store_true",
                    help="also write REPORT_errors.html and REPORT_errors.png: the most confident wrong answers, "
                         "before and after side by side with instruction, label and P(success)")
    operating_point_arg(ev)
    features_in_arg(ev)
    runtime_args(ev)
    ev.set_defaults(func=run)


def run(a) -> None:
    from spom.evaluate import (describe_sensitivity, episode_report, operating_points_report, save_predictions,
                               save_report)
    from spom.features.cache import FeatureCache
    from spom.operating import describe_realised
    from spom.predict import Predictor

    if a.video and a.no_labels:
        raise SpomError("--video needs labels (it scores the alarm against them): drop --no-labels")
    if a.confirm is not None:
        at_least("--confirm", a.confirm, 1)
    path = output_file("--report", a.report)
    pngs = [path.with_name(f"{path.stem}_{kind}.png") for kind in ("confusion", "reliability")]  # as write_report
    if a.sheet:
        pngs += [path.with_name(f"{path.stem}_errors.{ext}") for ext in ("html", "png")]  # as write_error_sheet
    refuse_overwriting_inputs({"--report": [path, *pngs]}, [a.data, *checkpoint_inputs(a.checkpoint)])
    if a.sheet and a.no_labels:
        raise SpomError("--sheet shows the wrong answers, which needs labels: drop --no-labels")
    pred = Predictor.load(a.checkpoint, a.device, a.precision, a.operating_point)
    ds = read_data(a)
    episodes = ds.split(a.split)
    if not episodes:
        raise SpomError(f"{a.data}: split '{a.split}' holds no valid episodes")
    unlabelled = [e.id for e in episodes if e.label is None]
    if unlabelled and not a.no_labels:
        raise SpomError(f"{a.data}: episode {unlabelled[0]} has no label ('succeeded' is null); "
                        "use --no-labels to only predict")
    cache = FeatureCache(cache_dir(a))
    table = pred.episode_table(episodes, cache, features_in=a.features_in)
    probs = pred.probs(table)
    extra = {"representations": pred.representations, "checkpoint": str(a.checkpoint),
             "data": str(a.data), "split": a.split, "device": pred.device}
    if a.no_labels:
        save_predictions(a.report, episodes, probs, pred, extra)
        print(f"wrote predictions for {len(episodes)} episodes to {a.report}")
        return
    report = episode_report(episodes, probs, pred.threshold, {**extra, **operating_points_report(pred, episodes, probs),
                                                             "instruction_sensitivity":
                                                             pred.instruction_sensitivity(table, episodes)})
    if a.video:
        from spom.video import video_report

        report["video"] = video_report(pred, episodes, a.confirm, cache, progress=True)
        if not report["video"]["n"]:
            raise SpomError(f"{a.data}: --video: no episode of split '{a.split}' has frames/")
    if a.sheet:
        from spom.sheet import write_error_sheet

        report["error_sheet"] = write_error_sheet(episodes, probs, pred.threshold, path.with_suffix(""))
    files = save_report(report, a.report, episodes, probs)
    print(f"accuracy {report['accuracy']:.4f} (95% CI {report['accuracy_ci95'][0]:.4f}-"
          f"{report['accuracy_ci95'][1]:.4f}), auroc {report['auroc']}, ece {report['ece']:.4f}, n {report['n']}")
    if a.video:
        v = report["video"]
        print(f"video: episode accuracy {v['episode_accuracy']:.4f}, median delay {v['delay_frames_median']} "
              f"frames, false alarms {v['false_alarm_rate']:.4f}, n {v['n']} (confirm {v['confirm']}; "
              f"{v['skipped_no_frames']} episodes without frames skipped)")
    print("operating point " + describe_realised(report["operating_point"]))
    print(describe_sensitivity(report["instruction_sensitivity"]))
    print(f"representations used: {json.dumps(pred.representations)}; device: {pred.device}")
    if a.sheet:
        sheet = report["error_sheet"]
        files += [sheet["html"], sheet["png"]]
        print(f"error sheet: the {sheet['shown']} most confident of {sheet['errors']} errors")
    print("wrote " + ", ".join(str(f) for f in files))
