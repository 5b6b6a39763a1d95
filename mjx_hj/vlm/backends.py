"""Judges that answer evaluation prompts: the protocol, an OpenAI-compatible chat-completions client (stdlib HTTP, cache, backoff), the privileged-label oracle, (``hf_backend.py``) local transformers VLMs and (``classifier.py``) the learned classifier."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import socket
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mjx_hj import outputs
from mjx_hj.errors import UserError

BACKENDS: tuple[str, ...] = ("openai", "hf", "oracle", "classifier")
RETRY_STATUS = (429, 500, 502, 503, 504)


class JudgeError(UserError):
    """A judge could not answer (server unreachable, timed out or refusing after all tries)."""


@runtime_checkable
class Judge(Protocol):
    """Anything that answers a prompt about images (uint8 [H, W, 3] each) with text."""

    name: str

    def answer(self, prompt: str, images: list[np.ndarray]) -> str: ...


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; accepted backends: {list(BACKENDS)}")
    return backend


def png_bytes(image: np.ndarray) -> bytes:
    """``image`` (uint8 [H, W, 3]) as PNG bytes (deterministic for equal pixels)."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"an image must be uint8 [H, W, 3], got {a.dtype} {list(a.shape)}")
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def cache_key(model: str, prompt: str, pngs: list[bytes]) -> str:
    """sha256 of the model, the prompt and every image's bytes: the response cache's key."""
    h = hashlib.sha256()
    for part in (model.encode(), prompt.encode()):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    for p in pngs:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()


class ResponseCache:
    """Answers on disk, ``DIR/<key[:2]>/<key>.json``, so a repeated or interrupted run asks nothing twice."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)

    def _path(self, key: str) -> Path:
        return self.dir / key[:2] / f"{key}.json"

    def get(self, key: str) -> str | None:
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
            if not isinstance(entry, dict) or entry.get("key") != key or not isinstance(entry.get("response"), str):
                raise ValueError("fields key/response missing or wrong")
        except (ValueError, UnicodeDecodeError) as err:
            raise ValueError(f"corrupt cache entry {path} ({err}); delete it (or the cache directory) to ask again") from None
        return entry["response"]

    def put(self, key: str, model: str, response: str) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        # atomic: an interrupted write leaves no half entry
        outputs.write_text_atomic(path, json.dumps({"key": key, "model": model, "response": response}))


class OpenAIJudge:
    """A chat-completions endpoint (vLLM, SGLang, Ollama, LM Studio, hosted APIs): images as
    base64 PNG data URLs, temperature 0, exponential backoff on 429/5xx and timeouts up to
    ``max_tries`` requests, an optional response cache. Thread-safe (the harness's pool calls it)."""

    def __init__(self, base_url: str, model: str, api_key_env: str | None = None, timeout: float = 120.0,
                 max_tries: int = 5, backoff_s: float = 1.0, max_backoff_s: float = 60.0,
                 cache_dir: str | Path | None = None, max_tokens: int = 512, temperature: float = 0.0):
        if not base_url or not base_url.startswith(("http://", "https://")):
            raise ValueError(f"--base-url {base_url!r} is not an http:// or https:// URL")
        if not model:
            raise ValueError("--model is empty; give the model name the server serves")
        if timeout <= 0 or max_tries < 1 or backoff_s < 0:
            raise ValueError(f"timeout {timeout} must be > 0, max_tries {max_tries} >= 1, backoff {backoff_s} >= 0")
        self.api_key = None
        if api_key_env:
            self.api_key = os.environ.get(api_key_env)
            if not self.api_key:
                raise ValueError(f"--api-key-env {api_key_env!r}: that environment variable is unset or empty; "
                                 "export it, or leave --api-key-env out for a server without a key")
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.name = model, f"openai:{model}"
        self.timeout, self.max_tries, self.backoff_s, self.max_backoff_s = timeout, max_tries, backoff_s, max_backoff_s
        self.max_tokens, self.temperature = max_tokens, temperature
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self._lock = threading.Lock()
        self.stats = {"requests": 0, "cache_hits": 0, "retries": 0}

    def _count(self, key: str) -> None:
        with self._lock:
            self.stats[key] += 1

    def answer(self, prompt: str, images: list[np.ndarray]) -> str:
        pngs = [png_bytes(im) for im in images]
        key = cache_key(self.model, prompt, pngs)
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                self._count("cache_hits")
                return hit
        content: list[dict[str, Any]] = [{"type": "text", "text": prompt}]
        content += [{"type": "image_url", "image_url": {"url": "data:image/png;base64," + base64.b64encode(p).decode()}}
                    for p in pngs]
        body = json.dumps({"model": self.model, "messages": [{"role": "user", "content": content}],
                           "temperature": self.temperature, "max_tokens": self.max_tokens}).encode()
        text = self._post(body)
        if self.cache is not None:
            self.cache.put(key, self.model, text)
        return text

    def _post(self, body: bytes) -> str:
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        last = ""
        for attempt in range(self.max_tries):
            if attempt:
                self._count("retries")
            self._count("requests")
            req = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
            wait = None
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    return _content(json.loads(resp.read().decode()), self.url)
            except urllib.error.HTTPError as err:
                detail = err.read()[:200].decode(errors="replace")
                if err.code not in RETRY_STATUS:
                    raise JudgeError(f"{self.url} answered HTTP {err.code}: {detail}") from None
                last = f"HTTP {err.code}"
                retry_after = err.headers.get("Retry-After") if err.headers else None
                if retry_after and retry_after.strip().replace(".", "", 1).isdigit():
                    wait = float(retry_after)
            except (TimeoutError, socket.timeout):
                last = f"no answer within {self.timeout} s"
            except urllib.error.URLError as err:
                if isinstance(err.reason, (TimeoutError, socket.timeout)):
                    last = f"no answer within {self.timeout} s"
                else:
                    raise JudgeError(f"{self.url} is unreachable ({err.reason})") from None
            except json.JSONDecodeError as err:
                raise JudgeError(f"{self.url} answered something that is not JSON ({err})") from None
            if attempt + 1 < self.max_tries:
                time.sleep(min(self.max_backoff_s, wait if wait is not None else self.backoff_s * 2 ** attempt))
        raise JudgeError(f"{self.url}: {last} after {self.max_tries} tries")


def _content(reply: Any, url: str) -> str:
    """The text of a chat-completions reply (``choices[0].message.content``, a string or text parts)."""
    try:
        content = reply["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise JudgeError(f"{url} answered without choices[0].message.content: {str(reply)[:200]}") from None
    if isinstance(content, list):
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise JudgeError(f"{url} answered content of type {type(content).__name__}, not text")
    return content


class OracleJudge:
    """Answers from the item's privileged labels (simulator truth) as strict JSON, through the same
    parser as every judge: the pipeline's check, accuracy 1.0 by construction."""

    name = "oracle"
    privileged = True

    def answer(self, prompt: str, images: list[np.ndarray]) -> str:
        raise UserError("the oracle answers from an item's labels: call answer_item(item, prompt, images)")

    def answer_item(self, item: Any, prompt: str, images: list[np.ndarray]) -> str:
        truth = item.truth
        if item.technique in ("single", "window"):
            obj = {"label_mode": "ternary_text" if item.technique == "single" else "window_binary",
                   "label_raw": "failure" if truth["failure"] else "not_failure",
                   "explanation_short": "privileged simulator labels", "confidence": 5}
        elif item.technique == "pairwise":
            obj = {"label_mode": "preference_ij", "pref_label": truth["pref"],
                   "explanation_short": "privileged simulator labels", "confidence": 5}
        else:
            obj = {"question_id": truth["question"], "answer_object": truth["answer"], "confidence": 5}
        return json.dumps(obj)


def make_judge(backend: str, **options: Any) -> Any:
    """The judge ``backend`` names (:data:`BACKENDS`); openai takes :class:`OpenAIJudge`'s options,
    hf :class:`mjx_hj.vlm.hf_backend.HFJudge`'s (``model_dir``, ``max_new_tokens``, ``device``, ``dtype``, ``cache_dir``),
    classifier ``directory`` and ``allow_trained`` (:class:`mjx_hj.vlm.classifier.ClassifierJudge`)."""
    check_backend(backend)
    if backend == "oracle":
        return OracleJudge()
    if backend == "classifier":
        from mjx_hj.vlm.classifier import ClassifierJudge

        if not options.get("directory"):
            raise ValueError("the classifier backend needs --classifier DIR (made by mjx-hj vlm-train-classifier)")
        return ClassifierJudge(options["directory"], allow_trained=bool(options.get("allow_trained")))
    if backend == "hf":
        from mjx_hj.vlm.hf_backend import make_hf_judge

        return make_hf_judge(**options)
    if not options.get("base_url") or not options.get("model"):
        raise ValueError("the openai backend needs --base-url and --model")
    return OpenAIJudge(**options)
