"""Baselines of the paper's comparison table (docs/baselines.md), each a real method on the same
data. So far: MLLM judges (judges.py), a multimodal LLM asked zero- or few-shot whether the robot
succeeded, over the OpenAI-compatible, Gemini and local Hugging Face backends.

Importing the package connects nowhere and loads nothing."""

from spom.baselines.judges import Judge, JudgeRun, evaluate_judge, judge_report

__all__ = ["Judge", "JudgeRun", "evaluate_judge", "judge_report"]
