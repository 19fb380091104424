"""`hf:<model id or folder>`: a local Hugging Face vision-language model as narrator
(InstructBLIP, BLIP-2 or LLaVA, chosen from the config's model_type), decoded with the paper's
settings (docs/paper.md) unless told otherwise."""

from __future__ import annotations

import threading

from spom.errors import SpomError
from spom.narration.narrator import Decoding, NarrationError, Narrator, register_narrator

_HF_FAMILIES = {  # config.model_type → (model class, processor class)
    "instructblip": ("InstructBlipForConditionalGeneration", "InstructBlipProcessor"),
    "blip-2": ("Blip2ForConditionalGeneration", "Blip2Processor"),
    "llava": ("LlavaForConditionalGeneration", "LlavaProcessor"),
}


@register_narrator("hf")
class HFNarrator(Narrator):
    """A local vision-language model. Loaded on the first describe (a 7B model takes minutes)."""

    spec_form = "hf:<model id or folder>"

    def __init__(self, name_or_path: str, decoding: Decoding | None = None, device=None):
        self.name = name_or_path
        self.decoding = decoding or Decoding()
        self.device = None if device is None else str(device)  # a torch.device too
        self.id = f"hf:{name_or_path}@{self.decoding.tag()}"
        self._model = self._processor = None
        self._lock = threading.Lock()

    def to(self, device) -> "HFNarrator":
        self.device = str(device)  # used when the model loads (first describe)
        return self

    @classmethod
    def from_spec(cls, spec, name, base_url, api_key_env, policy, decoding):
        if base_url:
            raise SpomError(f"narrator {spec!r}: --base-url is for API narrators (openai:, gemini:)")
        return cls(name, decoding)

    def _load(self) -> None:
        import torch
        import transformers

        from spom.backbones.hf import loading, transformers_major

        with loading("narrator model", self.name):
            cfg = transformers.AutoConfig.from_pretrained(self.name)
        if cfg.model_type not in _HF_FAMILIES:
            raise SpomError(f"narrator model {self.name!r}: model type {cfg.model_type!r} is not a supported "
                            f"vision-language family ({', '.join(_HF_FAMILIES)})")
        model_cls, proc_cls = (getattr(transformers, n) for n in _HF_FAMILIES[cfg.model_type])
        self.device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        kwargs = {}
        if self.device.startswith("cuda"):  # half precision: a 7B model fits a 24 GB card
            kwargs["dtype" if transformers_major() >= 5 else "torch_dtype"] = torch.float16
        self._processor = proc_cls.from_pretrained(self.name)
        self._model = model_cls.from_pretrained(self.name, **kwargs).to(self.device).eval()
        self._llava = cfg.model_type == "llava"

    def _text(self, prompt: str) -> str:
        if not self._llava:
            return prompt
        conv = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        if getattr(self._processor, "chat_template", None):
            return self._processor.apply_chat_template(conv, add_generation_prompt=True)
        return f"USER: <image>\n{prompt} ASSISTANT:"  # the llava-1.5 format

    def describe(self, image, prompt: str) -> str:
        import torch
        from PIL import Image

        from spom.data.images import load_rgb

        with self._lock:
            if self._model is None:
                self._load()
        rgb = Image.fromarray(load_rgb(image))
        inputs = self._processor(images=rgb, text=self._text(prompt), return_tensors="pt").to(self.device)
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self._model.dtype)
        d = self.decoding
        with torch.inference_mode():
            out = self._model.generate(**inputs, num_beams=d.num_beams, max_new_tokens=d.max_new_tokens,
                                       repetition_penalty=d.repetition_penalty, do_sample=False)
        ids = inputs["input_ids"]
        if out.shape[1] >= ids.shape[1] and torch.equal(out[0, :ids.shape[1]], ids[0]):
            out = out[:, ids.shape[1]:]  # decoder-only LMs echo the prompt first
        text = self._processor.batch_decode(out, skip_special_tokens=True)[0]
        if not text.strip():
            raise NarrationError("the model generated no text")
        return text.strip()
