"""Baselines of the paper's comparison table (docs/baselines.md), each a real method on the same
data. MLLM judges (judges.py), a multimodal LLM asked zero- or few-shot whether the robot
succeeded, over the OpenAI-compatible, Gemini and local Hugging Face backends; the Xiao et al.
style classifier on pooled frozen embeddings (xiao.py).

Importing the package connects nowhere and loads nothing."""

from spom.baselines.judges import Judge, JudgeRun, evaluate_judge, judge_report
from spom.baselines.xiao import XiaoClassifier, XiaoConfig, pooled_sources

__all__ = ["Judge", "JudgeRun", "evaluate_judge", "judge_report", "XiaoClassifier", "XiaoConfig", "pooled_sources"]
