"""The ``hf`` judge: a local transformers vision-language model (``AutoModelForImageTextToText``) from a directory, greedy decoding, no downloads."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np

from mjx_hj.vlm.backends import ResponseCache, cache_key, png_bytes

DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
DTYPES: tuple[str, ...] = ("auto", "float32", "bfloat16", "float16")


def check_model_dir(directory: str | Path | None) -> Path:
    """``directory`` if it holds a saved transformers model (any model_type; the encoders'
    check, :func:`mjx_hj.vl.encoders.read_model_type`); else an error naming it and what is
    missing. Checked before torch is imported."""
    if not directory:
        raise ValueError("the hf backend needs --model-dir DIR (a local transformers VLM directory, e.g. "
                         "Qwen2.5-VL-7B-Instruct downloaded beforehand)")
    from mjx_hj.vl.encoders import read_model_type

    read_model_type(str(directory), label="--model-dir", accepted=None)
    return Path(directory)


class HFJudge:
    """A local image-text-to-text model: the prompt and the images (in order, images first) through
    the processor's chat template, greedy ``generate`` (``do_sample=False``) of at most
    ``max_new_tokens``, the new tokens decoded. One generation at a time (a lock: the harness's
    pool may call it from several threads); an optional response cache keyed by the model
    directory's hash, the generation settings, the prompt and the images."""

    def __init__(self, model_dir: str | Path, max_new_tokens: int = 256, device: str = "auto", dtype: str = "auto",
                 cache_dir: str | Path | None = None):
        from mjx_hj.vl.encoders import directory_hash, load_part, offline_transformers

        directory = check_model_dir(model_dir)
        if isinstance(max_new_tokens, bool) or not isinstance(max_new_tokens, int) or max_new_tokens < 1:
            raise ValueError(f"--max-new-tokens {max_new_tokens!r} must be an integer >= 1")
        if device not in DEVICES:
            raise ValueError(f"--device {device!r} is not one of {list(DEVICES)}")
        if dtype not in DTYPES:
            raise ValueError(f"--dtype {dtype!r} is not one of {list(DTYPES)}")
        torch, transformers = offline_transformers("the hf VLM judge")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        elif device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: torch sees no CUDA device; use --device cpu")
        self.processor = load_part("processor", str(directory), transformers.AutoProcessor.from_pretrained)
        if getattr(self.processor, "chat_template", None) is None:
            raise ValueError(f"the processor of {directory} has no chat template (chat_template.jinja or "
                             "chat_template in processor_config.json); an instruction-tuned VLM has one")
        torch_dtype = "auto" if dtype == "auto" else getattr(torch, dtype)
        self.model = load_part("model", str(directory), transformers.AutoModelForImageTextToText.from_pretrained,
                                dtype=torch_dtype).to(device).eval()
        self.torch, self.device, self.max_new_tokens = torch, device, max_new_tokens
        self.directory, self.weights_hash = directory, directory_hash(str(directory))
        self.name = f"hf:{directory.name}"
        # The answer depends on the weights and the generation length, not on where the directory lies.
        self.cache_model = f"hf:{self.weights_hash}:greedy:max_new_tokens={max_new_tokens}"
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self._lock = threading.Lock()
        self.stats = {"generations": 0, "cache_hits": 0}

    def answer(self, prompt: str, images: list[np.ndarray]) -> str:
        pngs = [png_bytes(im) for im in images]  # also validates the images
        key = cache_key(self.cache_model, prompt, pngs)
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                with self._lock:
                    self.stats["cache_hits"] += 1
                return hit
        with self._lock:
            text = self._generate(prompt, images)
            self.stats["generations"] += 1
        if self.cache is not None:
            self.cache.put(key, self.cache_model, text)
        return text

    def _generate(self, prompt: str, images: list[np.ndarray]) -> str:
        from PIL import Image

        content = [{"type": "image"} for _ in images] + [{"type": "text", "text": prompt}]
        chat = self.processor.apply_chat_template([{"role": "user", "content": content}],
                                                  add_generation_prompt=True, tokenize=False)
        pil = [Image.fromarray(np.asarray(im, np.uint8)) for im in images]
        inputs = self.processor(text=[chat], images=pil or None, return_tensors="pt").to(self.device)
        with self.torch.inference_mode():
            # greedy: temperature has no effect; None silences generation_config's sampling defaults
            out = self.model.generate(**inputs, do_sample=False, max_new_tokens=self.max_new_tokens,
                                      temperature=None, top_p=None, top_k=None)
        new = out[0, inputs["input_ids"].shape[1]:]
        return self.processor.decode(new, skip_special_tokens=True)


def make_hf_judge(**options: Any) -> HFJudge:
    """:class:`HFJudge` from the CLI's options (``model_dir``, ``max_new_tokens``, ``device``, ``dtype``, ``cache_dir``)."""
    return HFJudge(options.get("model_dir"), **{k: v for k, v in options.items() if k != "model_dir"})
