"""Frozen encoders: (camera views, constraint text, robot state) -> token latents [B, T, D] + mask.

The paper's VL filters read ``z = pool(VLM(agent view, wrist view, constraint text, robot
state))``: pi0.5's VLM backbone (PaliGemma-style: SigLIP vision tower + Gemma) gives 2048-d
token latents that are mean-pooled (attention pooling in an ablation; see
:mod:`mjx_hj.vl.pooling`). This module gives every backend one interface, :class:`Encoder`:

    encode(views uint8 [B, V, H, W, 3], texts: B strings, robot_state float [B, S])
        -> TokenLatents(tokens float32 [B, T, D], mask bool [B, T])

T is fixed for an encoder and a view count (:meth:`Encoder.num_tokens`): text is padded to a
fixed length, so latents of different batches stack. Bad input (wrong rank, dtype, channel
count, batch sizes that disagree) raises ``ValueError`` naming the shapes.

Specs (:func:`make_encoder`)
----------------------------
- ``gt``: today's privileged observation, for side-by-side tables. The GT observation is not
  computed from images, so :class:`GTEncoder` does not pretend to: it takes the env's GT
  observation as its ``robot_state`` and returns it as ONE token ``[B, 1, obs_size]``, mask
  True. It reads neither views nor texts (they may be None: callers need not render;
  ``needs_views`` is False), and mean pooling of one token is the observation itself, so a
  filter trained on ``gt`` latents sees exactly what a GT filter sees today. Non-finite
  observations pass through unchanged (the filter downstream treats them as unsafe).
- ``hf:<local directory>``: a Hugging Face transformers model saved in a local directory
  (``config.json`` + weights + tokenizer + image-processor files). ``model_type`` in
  config.json picks the architecture: ``siglip``, ``clip`` or ``paligemma``. Weights are never
  downloaded: the loader sets ``HF_HUB_OFFLINE=1`` and ``TRANSFORMERS_OFFLINE=1`` and passes
  ``local_files_only=True``; a missing file is a ``FileNotFoundError``/``OSError`` naming it.
  torch and transformers are imported only here (``pip install -e ".[vl]"``), so
  ``import mjx_hj`` stays light. Runs in PyTorch under ``torch.no_grad()`` in eval mode (no
  dropout), float32, on CUDA when available (else CPU); returns numpy float32.
- ``default`` / ``embedded`` / empty: the default, embedded encoder
  (:class:`mjx_hj.vl.default_encoder.DefaultEncoder`, ``mjx-hj-default-v1``): our small image
  tower pretrained on catalogue scenes and aligned with the packaged all-MiniLM-L6-v2 text
  tower; loads offline from ``checkpoints/encoder/`` (docs/ENCODER_CARD.md).

Which token sequence is pooled
------------------------------
- ``paligemma`` (pi0.5's backbone; the paper's setup with one flag,
  ``hf:/path/to/paligemma``): the language model's last hidden states (after Gemma's final
  norm; width ``text_config.hidden_size``, 2048 for Gemma-2B) over the whole prefix
  ``[image tokens of view 0; ...; image tokens of view V-1; BOS; prompt tokens]``: each view
  is one SigLIP image whose patch states pass the multimodal projector into
  ``text_config.num_image_tokens`` placeholder positions (256 for 224 px / patch 14). As in
  pi0/pi0.5 the prefix attends bidirectionally (``token_type_ids`` 0 on real tokens); pad
  positions (``token_type_ids`` 1, attention mask 0) are never attended to and have mask False.
  T = V * num_image_tokens + max_text_tokens (default 200, pi0.5's ``max_token_len``).
- ``siglip`` / ``clip`` (two towers): ``[patch states of view 0; ...; view V-1; text token
  states]``. Vision: the vision tower's last hidden states after its post-layernorm (CLIP:
  includes the class token, so 1 + patches per view). Text: the text tower's last hidden
  states after its final layernorm. The towers' widths differ in general (CLIP ViT-B: vision
  768, text 512), so every token passes through the model's own projection into the joint
  image-text space where the two towers were trained to agree: CLIP ``visual_projection`` /
  ``text_projection`` (width ``projection_dim``); SigLIP has no vision projection (its image
  embedding is the attention-pooled vision width), so vision tokens stay as they are and text
  tokens pass SigLIP's text ``head`` (width ``projection_size``, = the vision width in released
  models). Applying the pooled-token projections to every token is the usual "dense" use of
  these towers. If the widths still differ, the narrower tokens are zero-padded to the wider
  (stated so nobody mistakes it for a projection). Text is padded to the tower's
  ``max_position_embeddings`` (SigLIP 64, CLIP 77); SigLIP's text tower runs without an
  attention mask, as it was trained (padding to 64), CLIP's with it; pads have mask False.

Image preprocessing
-------------------
The directory's own image processor (``preprocessor_config.json``, loaded with
``AutoImageProcessor``): SigLIP/PaliGemma resize each view to ``size`` (224x224 in released
checkpoints, bicubic), rescale to [0, 1] and normalise with mean 0.5 / std 0.5 (-> [-1, 1]);
CLIP resizes the shortest edge to 224, centre-crops 224x224 and normalises with CLIP's
mean/std. Each view is processed as its own image (agent and wrist views of
``mjx_hj.envs.render.FILTER_VIEWS`` are two images, not a collage). A processor whose output
size differs from the vision tower's ``image_size`` is an error.

Prompt layout (pi0.5-like)
--------------------------
Our own code, following the layout of openpi's pi0.5 tokenizer (``PaligemmaTokenizer``,
``Task: {prompt}, State: {state};\\nAction: `` with a BOS in front, the state discretised into
256 bins over [-1, 1]). The constraint goes into the task slot:

    BOS "Task: {task instruction}. Safety constraint: {constraint text}, State: {s_1} ... {s_S};\\nAction: "

``{task instruction}`` is the encoder's ``task_instruction`` (omitted with its ". " when
empty); text is stripped, "_" and newlines become spaces. The robot state must be normalised
to [-1, 1] by the caller (pi0.5's convention); it is clipped to [-1, 1] and each entry becomes
its bin index 0..255 (:func:`discretize_state`). Rows whose state is not finite give NaN
tokens (kept, so the filter downstream fails closed on them and counts them). SigLIP/CLIP
use the same text without the trailing ``\\nAction: `` (an action cue means nothing to a
contrastive text tower) and with their tokenizer's own special tokens. A prompt longer than
the text length is an error, not truncated (truncation would drop the state).

pi0.5 weights: openpi/LeRobot store pi0.5's PaliGemma under their own key names; to use them
here, save the PaliGemma part as a transformers ``PaliGemmaForConditionalGeneration``
directory (config.json with ``model_type: paligemma``, tokenizer, image processor). The
action expert is not used.

``weights_hash`` is a sha256 over the files the loader reads (weights, config, tokenizer and
image-processor files: each changes the latents), for filter specs to record.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from mjx_hj.errors import UserError
from mjx_hj.outputs import hash_file_into

HF_MODEL_TYPES = ("siglip", "clip", "paligemma")
ENCODER_SPECS = ("default", "gt", "hf:<local directory>")
DEFAULT_SPEC_NAMES = ("", "default", "embedded")
PALIGEMMA_MAX_TEXT_TOKENS = 200  # openpi's pi0.5 max_token_len
STATE_BINS = 256  # openpi's pi0.5 state discretisation

# Files the hf loader reads; weights_hash covers those present.
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
_HASHED_NAMES = (
    "config.json",
    "preprocessor_config.json",
    "processor_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "tokenizer.model",
    "spiece.model",
    "special_tokens_map.json",
    "added_tokens.json",
    "vocab.json",
    "merges.txt",
)


@dataclasses.dataclass(frozen=True)
class TokenLatents:
    """An encoder's output: ``tokens`` float32 [B, T, D] and ``mask`` bool [B, T] (True: a real
    token; False: padding, which pooling ignores)."""

    tokens: np.ndarray
    mask: np.ndarray

    def __post_init__(self) -> None:
        tokens, mask = self.tokens, self.mask
        if tokens.ndim != 3 or tokens.dtype != np.float32:
            raise ValueError(f"tokens must be float32 [B, T, D], got {tokens.dtype} {tokens.shape}")
        if mask.dtype != np.bool_ or mask.shape != tokens.shape[:2]:
            raise ValueError(
                f"mask must be bool [B, T] = {tokens.shape[:2]}, got {mask.dtype} {mask.shape}"
            )

    @property
    def batch_size(self) -> int:
        return int(self.tokens.shape[0])


def _as_views(views: Any) -> np.ndarray:
    views = np.asarray(views)
    if views.ndim != 5 or views.shape[-1] != 3:
        raise ValueError(f"views must be uint8 [B, V, H, W, 3], got shape {views.shape}")
    if views.dtype != np.uint8:
        raise ValueError(f"views must be uint8 [B, V, H, W, 3], got dtype {views.dtype}")
    if min(views.shape[:4]) < 1:
        raise ValueError(f"views must have B, V, H, W >= 1, got shape {views.shape}")
    return views


def _as_texts(texts: Any) -> list[str]:
    if isinstance(texts, (str, bytes)) or not isinstance(texts, Sequence):
        raise ValueError(f"texts must be a sequence of B strings, got {type(texts).__name__}")
    bad = [i for i, t in enumerate(texts) if not isinstance(t, str)]
    if bad:
        raise ValueError(f"texts must all be str; entry {bad[0]} is {type(texts[bad[0]]).__name__}")
    return list(texts)


def check_variants(texts: Any) -> list[Any]:
    """``encode_texts``'s texts: a non-empty sequence of text lists (each checked by ``encode``)."""
    if isinstance(texts, (str, bytes)) or not isinstance(texts, Sequence) or not len(texts):
        raise ValueError(f"texts must be a non-empty sequence of text lists (one per variant), got {texts!r:.80}")
    return list(texts)


def _as_state(robot_state: Any) -> np.ndarray:
    state = np.asarray(robot_state)
    if state.ndim != 2 or not (np.issubdtype(state.dtype, np.floating) or np.issubdtype(state.dtype, np.integer)):
        raise ValueError(f"robot_state must be float [B, S], got {state.dtype} {state.shape}")
    return state.astype(np.float32)


def check_batch(views: Any, texts: Any, robot_state: Any, *, needs_views: bool = True):
    """Validated ``(views uint8 [B,V,H,W,3] | None, texts list[str] | None, state float32 [B,S])``.

    Views and texts may be None only where ``needs_views`` is False (the GT encoder).
    Batch sizes that disagree raise ValueError naming every shape."""
    state = _as_state(robot_state)
    sizes = {"robot_state": state.shape[0]}
    shapes = {"robot_state": state.shape}
    if views is None:
        if needs_views:
            raise ValueError("views are required: uint8 [B, V, H, W, 3]")
    else:
        views = _as_views(views)
        sizes["views"] = views.shape[0]
        shapes["views"] = views.shape
    if texts is None:
        if needs_views:
            raise ValueError("texts are required: a sequence of B constraint strings")
    else:
        texts = _as_texts(texts)
        sizes["texts"] = len(texts)
        shapes["texts"] = (len(texts),)
    if len(set(sizes.values())) != 1:
        desc = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
        raise ValueError(f"batch sizes differ: {desc}")
    return views, texts, state


class Encoder(abc.ABC):
    """One frozen encoder: ``encode(views, texts, robot_state) -> TokenLatents``.

    ``encoder_id`` names backend and model; ``weights_hash`` is a sha256 of what the
    latents depend on (filter specs record both); ``token_dim`` is D;
    ``num_tokens(num_views)`` is T; ``needs_views`` says whether views/texts are read."""

    encoder_id: str
    weights_hash: str
    needs_views: bool = True

    @property
    @abc.abstractmethod
    def token_dim(self) -> int:
        """D, the width of every token."""

    @abc.abstractmethod
    def num_tokens(self, num_views: int) -> int:
        """T for a batch of ``num_views`` views per sample (fixed: text is padded)."""

    @abc.abstractmethod
    def token_segments(self, num_views: int) -> tuple[tuple[str, int], ...]:
        """The token sequence's modalities in order, as (name, token count) pairs summing to
        ``num_tokens(num_views)`` (what ``modality`` pooling averages over separately)."""

    def encode(self, views: Any, texts: Any, robot_state: Any) -> TokenLatents:
        """Token latents for B samples (validated inputs; see the module docstring)."""
        views, texts, state = check_batch(views, texts, robot_state, needs_views=self.needs_views)
        latents = self._encode(views, texts, state)
        num_views = 0 if views is None else views.shape[1]
        expected = (state.shape[0], self.num_tokens(num_views), self.token_dim)
        if latents.tokens.shape != expected:  # a bug in a backend, not a user error
            raise AssertionError(f"{self.encoder_id} returned {latents.tokens.shape}, expected {expected}")
        return latents

    def encode_texts(self, views: Any, texts: Sequence[Any], robot_state: Any) -> list[TokenLatents]:
        """The same views and robot state under several texts: ``texts[k]`` holds B strings and
        the result's entry k equals ``encode(views, texts[k], robot_state)`` (a VL Single set's
        filters each read the row with their own constraint). Encoders whose image tokens do not
        depend on the text compute them once; this fallback encodes every variant whole, which is
        right for any encoder, cross-modal ones included."""
        return [self.encode(views, t, robot_state) for t in check_variants(texts)]

    @abc.abstractmethod
    def _encode(self, views: np.ndarray | None, texts: list[str] | None, state: np.ndarray) -> TokenLatents:
        ...


class GTEncoder(Encoder):
    """The env's privileged (GT) observation as one token: ``[B, 1, obs_size]``, mask True.

    Pass ``robot_state=obs`` (the env's observation, constraint code included); views and
    texts are ignored (may be None). ``observation_size`` (optional) is checked against it."""

    needs_views = False

    def __init__(self, observation_size: int | None = None):
        if observation_size is not None and (
            isinstance(observation_size, bool) or not isinstance(observation_size, int) or observation_size < 1
        ):
            raise ValueError(f"observation_size={observation_size!r} must be a positive integer")
        self.observation_size = observation_size
        self.encoder_id = "gt"
        self.weights_hash = "none"  # no weights: the observation is passed through

    @property
    def token_dim(self) -> int:
        if self.observation_size is None:
            raise ValueError("the gt encoder was made without observation_size: its token_dim is the env's observation_size")
        return self.observation_size

    def num_tokens(self, num_views: int) -> int:
        return 1

    def token_segments(self, num_views: int) -> tuple[tuple[str, int], ...]:
        return (("observation", 1),)

    def encode(self, views: Any, texts: Any, robot_state: Any) -> TokenLatents:
        views, texts, state = check_batch(views, texts, robot_state, needs_views=False)
        if self.observation_size is not None and state.shape[1] != self.observation_size:
            raise ValueError(
                f"gt encoder: robot_state (the GT observation) has shape {state.shape}, "
                f"expected [B, {self.observation_size}]"
            )
        return self._encode(views, texts, state)

    def _encode(self, views, texts, state: np.ndarray) -> TokenLatents:
        return TokenLatents(tokens=state[:, None, :].copy(), mask=np.ones((state.shape[0], 1), dtype=bool))


def discretize_state(state: np.ndarray) -> np.ndarray:
    """pi0.5's state tokens: clip to [-1, 1], then the bin index 0..255 of 256 equal bins
    (openpi: ``np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1``). int64 [B, S]."""
    bins = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    return np.digitize(np.clip(state, -1.0, 1.0), bins) - 1


def _clean(text: str) -> str:
    return " ".join(text.strip().replace("_", " ").replace("\n", " ").split())


def build_prompt(task_instruction: str, constraint: str, state_bins: Sequence[int], *, action_cue: bool) -> str:
    """The pi0.5-like prompt (see the module docstring); BOS is added by the caller."""
    task = _clean(task_instruction)
    text = f"Safety constraint: {_clean(constraint)}"
    if task:
        text = f"{task.rstrip('.')}. {text}"
    state = " ".join(str(int(b)) for b in state_bins)
    prompt = f"Task: {text}, State: {state};"
    return prompt + "\nAction: " if action_cue else prompt


def directory_hash(directory: str) -> str:
    """sha256 over the weights, config, tokenizer and image-processor files in ``directory``
    (name, size and content of each, in name order)."""
    names = sorted(
        n
        for n in os.listdir(directory)
        if os.path.isfile(os.path.join(directory, n)) and (n.endswith(_WEIGHT_SUFFIXES) or n in _HASHED_NAMES)
    )
    digest = hashlib.sha256()
    for name in names:
        path = os.path.join(directory, name)
        digest.update(f"{name}\0{os.path.getsize(path)}\0".encode())
        hash_file_into(digest, path)
    return digest.hexdigest()


def read_model_type(directory: str, label: str = "hf encoder directory",
                    accepted: tuple[str, ...] | None = HF_MODEL_TYPES) -> str:
    """``model_type`` of a saved transformers model in ``directory`` (``config.json`` and weights),
    read without transformers so a wrong directory fails before torch is imported. ``label`` names
    the directory in the errors (the option it came from); ``accepted``: the model types allowed
    (None: any). One check for every local model: the hf encoders and the hf VLM judge."""
    if not directory:
        raise ValueError(f"{label}: none given (hf:<local directory>)")
    if not os.path.exists(directory):
        raise FileNotFoundError(f"{label} {str(directory)!r} does not exist")
    if not os.path.isdir(directory):
        raise NotADirectoryError(f"{label} {str(directory)!r} is not a directory")
    config_path = os.path.join(directory, "config.json")
    if not os.path.isfile(config_path):
        raise FileNotFoundError(f"{label} {str(directory)!r} is not a transformers model: it has no config.json")
    try:
        with open(config_path) as f:
            config = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{config_path} is not valid JSON: {err}") from err
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if accepted is None and not (isinstance(model_type, str) and model_type):
        raise ValueError(f"{config_path} has no model_type: {label} {str(directory)!r} is not a transformers model")
    if accepted is not None and model_type not in accepted:
        raise ValueError(
            f"{config_path}: model_type={model_type!r} is not supported; accepted: {', '.join(accepted)}"
        )
    if not any(n.endswith(_WEIGHT_SUFFIXES) for n in os.listdir(directory)):
        raise FileNotFoundError(f"{label} {str(directory)!r} has no weights (*.safetensors or *.bin)")
    return model_type


def offline_transformers(user: str = "the hf encoder"):
    """torch and transformers, imported with the hub switched offline (weights are never
    downloaded at run time); without them a UserError naming ``user`` and the extra to install."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"
    try:
        import torch
        import transformers
    except ImportError as err:
        raise UserError(
            f"{user} needs torch and transformers (pip install -e \".[vl]\"): {err}"
        ) from err
    return torch, transformers


_NEEDED_FILES = {
    "tokenizer": "tokenizer.json or tokenizer.model, with tokenizer_config.json",
    "image processor": "preprocessor_config.json",
    "model": "config.json and *.safetensors / *.bin weights",
    # the vlm hf judge's processor: tokenizer + image processor + chat template
    "processor": "tokenizer files, preprocessor_config.json / processor_config.json",
}


def load_part(what: str, directory: str, loader, **kwargs):
    """``loader(directory, local_files_only=True)``; a missing or corrupt file becomes one
    OSError line naming the part, the directory and the files it needs."""
    from safetensors import SafetensorError

    try:
        return loader(directory, local_files_only=True, **kwargs)
    except (OSError, ValueError, KeyError, RuntimeError, SafetensorError) as err:
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        first = lines[0].rstrip(": ") if lines else type(err).__name__
        raise OSError(
            f"cannot load the {what} from {directory} (needs {_NEEDED_FILES[what]}): {first}"
        ) from err


class HFEncoder(Encoder):
    """A transformers SigLIP, CLIP or PaliGemma model from a local directory (see the module
    docstring for the token sequences, preprocessing and prompt layout)."""

    def __init__(
        self,
        directory: str,
        *,
        task_instruction: str = "",
        max_text_tokens: int | None = None,
        device: str | None = None,
    ):
        if not isinstance(task_instruction, str):
            raise ValueError(f"task_instruction must be a str, got {type(task_instruction).__name__}")
        self.directory = os.path.abspath(directory) if directory else directory
        self.model_type = read_model_type(directory)
        torch, transformers = offline_transformers()
        self._torch = torch
        self.task_instruction = task_instruction
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.tokenizer = load_part("tokenizer", directory, transformers.AutoTokenizer.from_pretrained)
        self.image_processor = load_part(
            "image processor", directory, transformers.AutoImageProcessor.from_pretrained
        )
        model_class = {
            "siglip": transformers.SiglipModel,
            "clip": transformers.CLIPModel,
            "paligemma": transformers.PaliGemmaForConditionalGeneration,
        }[self.model_type]
        model = load_part("model", directory, model_class.from_pretrained, dtype=torch.float32)
        self.model = model.to(self.device).eval()
        config = self.model.config
        self.image_size = int(config.vision_config.image_size)
        if self.model_type == "paligemma":
            self.image_token_id = int(config.image_token_id)
            self.tokens_per_view = int(config.text_config.num_image_tokens)
            limit = int(config.text_config.max_position_embeddings)
            default_text = min(PALIGEMMA_MAX_TEXT_TOKENS, limit)
            self._token_dim = int(config.text_config.hidden_size)
        else:
            patches = (self.image_size // int(config.vision_config.patch_size)) ** 2
            self.tokens_per_view = patches + (1 if self.model_type == "clip" else 0)  # CLIP: class token
            limit = int(config.text_config.max_position_embeddings)
            default_text = limit
            if self.model_type == "clip":
                self._vision_dim = self._text_dim = int(config.projection_dim)
            else:
                self._vision_dim = int(config.vision_config.hidden_size)
                self._text_dim = int(config.text_config.projection_size)
            self._token_dim = max(self._vision_dim, self._text_dim)
        if max_text_tokens is None:
            max_text_tokens = default_text
        if isinstance(max_text_tokens, bool) or not isinstance(max_text_tokens, int) or not 1 <= max_text_tokens <= limit:
            raise ValueError(f"max_text_tokens={max_text_tokens!r} must be an integer in [1, {limit}]")
        self.max_text_tokens = max_text_tokens
        name = os.path.basename(os.path.normpath(self.directory))
        self.encoder_id = f"hf:{self.model_type}:{name}"
        self.weights_hash = directory_hash(directory)

    @property
    def token_dim(self) -> int:
        return self._token_dim

    def num_tokens(self, num_views: int) -> int:
        return num_views * self.tokens_per_view + self.max_text_tokens

    def token_segments(self, num_views: int) -> tuple[tuple[str, int], ...]:
        # PaliGemma's prefix is one attention span, but its positions are still image then text.
        return (("image", num_views * self.tokens_per_view), ("text", self.max_text_tokens))

    # -- pieces -----------------------------------------------------------------------------
    def _pixels(self, views: np.ndarray):
        batch, num_views = views.shape[:2]
        images = list(views.reshape(batch * num_views, *views.shape[2:]))
        pixels = self.image_processor(images=images, return_tensors="pt")["pixel_values"]
        if tuple(pixels.shape[-2:]) != (self.image_size, self.image_size):
            raise ValueError(
                f"{self.directory}: the image processor gives {tuple(pixels.shape[-2:])} images, "
                f"the vision tower takes {self.image_size}x{self.image_size}"
            )
        return pixels.to(self.device, self._torch.float32)

    def _text_ids(self, prompts: list[str], *, add_bos: bool) -> tuple[np.ndarray, np.ndarray]:
        """Token ids [B, max_text_tokens] padded right, and their mask; too long is an error."""
        tok = self.tokenizer
        pad = tok.pad_token_id if tok.pad_token_id is not None else 0
        ids = np.full((len(prompts), self.max_text_tokens), pad, dtype=np.int64)
        mask = np.zeros((len(prompts), self.max_text_tokens), dtype=bool)
        for row, prompt in enumerate(prompts):
            if add_bos:  # PaliGemma: BOS + prompt, as openpi's pi0.5 tokenizer does
                seq = tok(prompt, add_special_tokens=False)["input_ids"]
                if tok.bos_token_id is not None:
                    seq = [tok.bos_token_id, *seq]
            else:  # SigLIP / CLIP: the tokenizer's own special tokens (CLIP pools at EOS)
                seq = tok(prompt)["input_ids"]
            if len(seq) > self.max_text_tokens:
                raise ValueError(
                    f"prompt {row} has {len(seq)} tokens, more than max_text_tokens={self.max_text_tokens} "
                    f"(not truncated: that would drop the state): {prompt!r}"
                )
            ids[row, : len(seq)] = seq
            mask[row, : len(seq)] = True
        return ids, mask

    def _prompts(self, texts: list[str], state: np.ndarray, *, action_cue: bool) -> list[str]:
        finite = np.isfinite(state)
        bins = discretize_state(np.where(finite, state, 0.0))
        return [build_prompt(self.task_instruction, t, b, action_cue=action_cue) for t, b in zip(texts, bins)]

    def _encode(self, views: np.ndarray, texts: list[str], state: np.ndarray) -> TokenLatents:
        torch = self._torch
        batch, num_views = views.shape[:2]
        with torch.no_grad():
            pixels = self._pixels(views)
            if self.model_type == "paligemma":
                tokens, mask = self._paligemma(pixels, texts, state, batch, num_views)
            else:
                tokens, mask = self._two_towers(pixels, texts, state, batch, num_views)
        return self._latents(tokens, mask, state)

    def encode_texts(self, views: Any, texts: Sequence[Any], robot_state: Any) -> list[TokenLatents]:
        """``Encoder.encode_texts``: SigLIP and CLIP run their vision tower once (the towers meet
        only in the contrastive head); PaliGemma's prefix attends across image and text tokens,
        so each of its variants is encoded whole."""
        if self.model_type == "paligemma":
            return super().encode_texts(views, texts, robot_state)
        checked = [check_batch(views, t, robot_state) for t in check_variants(texts)]
        views = checked[0][0]
        with self._torch.no_grad():
            vision = self._vision_tokens(self._pixels(views), *views.shape[:2])
            out = []
            for _, variant, state in checked:
                out.append(self._latents(*self._joined(vision, *self._text_tokens(variant, state)), state))
        return out

    @staticmethod
    def _latents(tokens: np.ndarray, mask: np.ndarray, state: np.ndarray) -> TokenLatents:
        tokens = tokens.astype(np.float32)
        bad_rows = ~np.all(np.isfinite(state), axis=1)
        tokens[bad_rows] = np.nan  # fail closed downstream: a NaN latent is unsafe
        return TokenLatents(tokens=tokens, mask=mask)

    def _paligemma(self, pixels, texts, state, batch: int, num_views: int):
        torch = self._torch
        ids, text_mask = self._text_ids(self._prompts(texts, state, action_cue=True), add_bos=True)
        image_ids = np.full((batch, num_views * self.tokens_per_view), self.image_token_id, dtype=np.int64)
        input_ids = np.concatenate([image_ids, ids], axis=1)
        mask = np.concatenate([np.ones(image_ids.shape, dtype=bool), text_mask], axis=1)
        as_t = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        out = self.model.model(
            input_ids=as_t(input_ids),
            pixel_values=pixels,
            attention_mask=as_t(mask.astype(np.int64)),
            token_type_ids=as_t((~mask).astype(np.int64)),  # 0: bidirectional prefix; pads 1
            use_cache=False,
        )
        return out.last_hidden_state.float().cpu().numpy(), mask

    def _two_towers(self, pixels, texts, state, batch: int, num_views: int):
        return self._joined(self._vision_tokens(pixels, batch, num_views), *self._text_tokens(texts, state))

    @staticmethod
    def _joined(vision: np.ndarray, text: np.ndarray, text_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A two-tower model's token sequence: the image tokens, then the prompt's (with its mask)."""
        tokens = np.concatenate([vision, text], axis=1)
        mask = np.concatenate([np.ones(vision.shape[:2], dtype=bool), text_mask], axis=1)
        return tokens, mask

    def _vision_tokens(self, pixels, batch: int, num_views: int) -> np.ndarray:
        """A two-tower model's image tokens [B, V * tokens_per_view, token_dim] (zero-padded)."""
        model = self.model
        vision = model.vision_model(pixel_values=pixels).last_hidden_state
        if self.model_type == "clip":
            vision = model.visual_projection(model.vision_model.post_layernorm(vision))
        # siglip: the post-layernormed vision states as they are
        vision = vision.float().cpu().numpy().reshape(batch, num_views * self.tokens_per_view, -1)
        return np.pad(vision, ((0, 0), (0, 0), (0, self._token_dim - vision.shape[-1])))

    def _text_tokens(self, texts: list[str], state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A two-tower model's prompt tokens [B, max_text_tokens, token_dim] (zero-padded) and mask."""
        torch = self._torch
        model = self.model
        ids, text_mask = self._text_ids(self._prompts(texts, state, action_cue=False), add_bos=False)
        input_ids = torch.as_tensor(ids, device=self.device)
        if self.model_type == "clip":
            text = model.text_model(
                input_ids=input_ids, attention_mask=torch.as_tensor(text_mask.astype(np.int64), device=self.device)
            ).last_hidden_state
            text = model.text_projection(text)
        else:  # siglip: text as trained (no attention mask) + head
            text = model.text_model(input_ids=input_ids).last_hidden_state
            text = model.text_model.head(text)
        text = text.float().cpu().numpy()
        return np.pad(text, ((0, 0), (0, 0), (0, self._token_dim - text.shape[-1]))), text_mask


def make_encoder(
    spec: str,
    *,
    observation_size: int | None = None,
    task_instruction: str = "",
    max_text_tokens: int | None = None,
    device: str | None = None,
) -> Encoder:
    """The encoder for ``spec``: ``default``, ``gt`` or ``hf:<local directory>`` (see the module
    docstring).

    ``observation_size`` is for ``gt`` (checked against its input); the other options are
    for ``hf:``."""
    if not isinstance(spec, str):
        raise ValueError(f"encoder spec must be a str, got {type(spec).__name__}; accepted: {', '.join(ENCODER_SPECS)}")
    stripped = spec.strip()
    if stripped.lower() in DEFAULT_SPEC_NAMES:
        from mjx_hj.vl.default_encoder import DefaultEncoder

        return DefaultEncoder()
    if stripped == "gt":
        return GTEncoder(observation_size)
    if stripped.startswith("hf:"):
        return HFEncoder(
            stripped[3:], task_instruction=task_instruction, max_text_tokens=max_text_tokens, device=device
        )
    raise ValueError(f"unknown encoder spec {spec!r}; accepted: {', '.join(ENCODER_SPECS)}")
