"""The paper's MLLM-judge prompts, verbatim (issue 14, from the paper's baseline section), and how
each style shows an episode: one image (before | after side by side) or two images.

{instruction} is the episode's instruction. The few-shot prompts name no instruction: each
example turn and the query carry theirs as "Instruction: '...'" (EXAMPLE_TEXT)."""

from __future__ import annotations

from dataclasses import dataclass

from spom.errors import SpomError

INSTRUCTBLIP_PROMPT = (
    "These two images show the robot executing the instruction '{instruction}'. Based on them, please "
    "predict whether the robot has successfully completed the task and answer with 'success' or 'failure'."
)

GEMINI_PROMPT = (
    "These images show the robot executing the instruction '{instruction}'. The first image shows the "
    "scene before the object manipulation by the robot and the second image shows the scene after. Based "
    "on the two images and the instruction, determine whether the robot has successfully completed the "
    "task and answer with 'true' or 'false'."
)
GEMINI_FEW_SHOT_PROMPT = (
    "These images show the robot executing an instruction. The first image shows the scene before the "
    "object manipulation by the robot and the second image shows the scene after. Based on the two images "
    "and the instruction, determine whether the robot has successfully completed the task and answer with "
    "only 'true' or 'false'."
)

GPT4V_PROMPT = (
    "These images, taken from a single viewpoint camera, show the robot executing the instruction "
    "'{instruction}'. Based on these images and the instruction, please determine whether the robot has "
    "successfully completed the task and answer with 'true' or 'false'."
)
GPT4V_FEW_SHOT_PROMPT = (
    "Two images, taken from a single viewpoint camera, show the robot executing an instruction. Based on "
    "the images and the instruction, please determine whether the robot has successfully completed the "
    "task and answer with 'true' or 'false'."
)

# Each few-shot example and the query: their instruction (the paper does not print this line).
EXAMPLE_TEXT = "Instruction: '{instruction}'"


@dataclass(frozen=True)
class Style:
    name: str
    side_by_side: bool  # one image, before and after concatenated (InstructBLIP), else two
    prompt: str  # zero-shot
    few_shot_prompt: str | None  # None: the paper ran this style zero-shot only
    answers: tuple[str, str]  # the words a few-shot example answers with: (success, failure)


STYLES = {
    "instructblip": Style("instructblip", True, INSTRUCTBLIP_PROMPT, None, ("success", "failure")),
    "gemini": Style("gemini", False, GEMINI_PROMPT, GEMINI_FEW_SHOT_PROMPT, ("true", "false")),
    "gpt4v": Style("gpt4v", False, GPT4V_PROMPT, GPT4V_FEW_SHOT_PROMPT, ("true", "false")),
}

# The style a backend family gets unless told: the paper's model of that family.
DEFAULT_STYLE = {"openai": "gpt4v", "gemini": "gemini", "hf": "instructblip"}


def get_style(name: str) -> Style:
    if name not in STYLES:
        raise SpomError(f"--style {name!r}: expected one of {', '.join(STYLES)}")
    return STYLES[name]


def fill(template: str, instruction: str) -> str:
    return template.replace("{instruction}", instruction)
