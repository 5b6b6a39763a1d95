"""mjx_hj.vl: the encoder interface (gt, hf:<dir> for SigLIP / CLIP / PaliGemma) and pooling.

The hf tests build tiny random-weight models of the real architectures (hidden 24-48, 2
layers, 32 px images, patch 8) with an offline WordLevel tokenizer and the real image
processors, save them with ``save_pretrained`` into a temp dir and load them through
``make_encoder("hf:<dir>")``: the real loading code and a real forward pass. The hub is
offline and socket connects are refused where loading is tested, so nothing can download.
"""

from __future__ import annotations

import os
import shutil

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import mjx_hj  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj.vl import POOLINGS, AttentionPooling, TokenLatents, make_encoder, make_pooling, mean_pool
from mjx_hj.vl.pooling import filter_input
from mjx_hj.vl.encoders import ENCODER_SPECS, build_prompt, directory_hash, discretize_state

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

ARCHS = ("siglip", "clip", "paligemma")
WORDS = (
    ["<pad>", "<unk>", "<bos>", "<eos>", "<image>"]
    + "Task Safety constraint State Action : , . ; pick up the cube avoid red blue mug and grasp green".split()
    + [str(i) for i in range(256)]
)
VOCAB = {w: i for i, w in enumerate(WORDS)}
PAD, UNK, BOS, EOS, IMAGE = range(5)
B, V, H, S = 2, 2, 24, 4  # renders of 24 px; the processors resize them to 32


def _tokenizer():
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    tok = Tokenizer(models.WordLevel(VOCAB, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A <eos>", special_tokens=[("<bos>", BOS), ("<eos>", EOS)]
    )
    return transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>"
    )


def _vision(hidden: int = 32) -> dict:
    return dict(
        hidden_size=hidden, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        image_size=32, patch_size=8,
    )


def _text(hidden: int, **extra) -> dict:
    return dict(
        vocab_size=len(VOCAB), hidden_size=hidden, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=4, max_position_embeddings=64, pad_token_id=PAD, bos_token_id=BOS,
        eos_token_id=EOS, **extra,
    )


def build_tiny(arch: str, directory: str) -> str:
    """A tiny random-weight ``arch`` model + tokenizer + image processor saved in ``directory``."""
    torch.manual_seed(0)
    if arch == "siglip":
        config = transformers.SiglipConfig(text_config=_text(24, projection_size=32), vision_config=_vision())
        model = transformers.SiglipModel(config)
        processor = transformers.SiglipImageProcessor(size={"height": 32, "width": 32})
    elif arch == "clip":
        config = transformers.CLIPConfig(text_config=_text(24), vision_config=_vision(), projection_dim=16)
        model = transformers.CLIPModel(config)
        processor = transformers.CLIPImageProcessor(
            size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}
        )
    else:
        text = _text(48, num_key_value_heads=1, head_dim=12, model_type="gemma")
        text["max_position_embeddings"] = 512
        config = transformers.PaliGemmaConfig(
            vision_config=dict(_vision(), projection_dim=48), text_config=text,
            image_token_id=IMAGE, projection_dim=48,
        )
        model = transformers.PaliGemmaForConditionalGeneration(config)
        processor = transformers.SiglipImageProcessor(size={"height": 32, "width": 32})
    os.makedirs(directory, exist_ok=True)
    model.save_pretrained(directory)
    _tokenizer().save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


@pytest.fixture(scope="module")
def tiny_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("vl")
    return {arch: build_tiny(arch, str(root / arch)) for arch in ARCHS}


@pytest.fixture(scope="module")
def encoders(tiny_dirs):
    return {arch: make_encoder(f"hf:{d}", task_instruction="pick up the cube", device="cpu") for arch, d in tiny_dirs.items()}


def _inputs(seed: int = 0):
    rng = np.random.default_rng(seed)
    views = rng.integers(0, 256, size=(B, V, H, H, 3), dtype=np.uint8)
    texts = ["avoid the red cube", "avoid the blue mug and the green cube"]
    state = rng.uniform(-1, 1, size=(B, S)).astype(np.float32)
    return views, texts, state




# -- hf backends --------------------------------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_shapes_mask_and_determinism(encoders, arch):
    enc = encoders[arch]
    views, texts, state = _inputs()
    out = enc.encode(views, texts, state)
    assert isinstance(out, TokenLatents)
    assert out.tokens.shape == (B, enc.num_tokens(V), enc.token_dim) and out.tokens.dtype == np.float32
    assert out.mask.shape == (B, enc.num_tokens(V)) and out.mask.dtype == np.bool_
    image_tokens = V * enc.tokens_per_view
    assert out.mask[:, :image_tokens].all()
    text_mask = out.mask[:, image_tokens:]
    assert 0 < text_mask[0].sum() < text_mask[1].sum() < enc.max_text_tokens  # second text is longer
    assert np.all(np.isfinite(out.tokens))
    again = enc.encode(views, texts, state)
    np.testing.assert_array_equal(out.tokens, again.tokens)
    np.testing.assert_array_equal(out.mask, again.mask)
    assert enc.encoder_id == f"hf:{arch}:{arch}"
    expected_dim = {"siglip": 32, "clip": 16, "paligemma": 48}[arch]
    assert enc.token_dim == expected_dim
    assert enc.tokens_per_view == {"siglip": 16, "clip": 17, "paligemma": 16}[arch]


@pytest.mark.parametrize("arch", ARCHS)
def test_latents_depend_on_image_text_and_state_per_sample(encoders, arch):
    enc = encoders[arch]
    views, texts, state = _inputs()
    base = enc.encode(views, texts, state)
    image_tokens = V * enc.tokens_per_view

    other_views = views.copy()
    other_views[0, 1] = 255 - other_views[0, 1]  # the wrist view of sample 0 only
    changed = enc.encode(other_views, texts, state)
    assert not np.allclose(changed.tokens[0][base.mask[0]], base.tokens[0][base.mask[0]])
    np.testing.assert_allclose(changed.tokens[1], base.tokens[1], rtol=1e-5, atol=1e-5)  # rows independent

    changed = enc.encode(views, ["avoid the green mug", texts[1]], state)
    text_part = base.mask[0, image_tokens:]
    assert not np.allclose(changed.tokens[0, image_tokens:][text_part], base.tokens[0, image_tokens:][text_part])
    np.testing.assert_allclose(changed.tokens[1], base.tokens[1], rtol=1e-5, atol=1e-5)

    other_state = state.copy()
    other_state[0, 0] = -other_state[0, 0]
    changed = enc.encode(views, texts, other_state)
    assert not np.allclose(changed.tokens[0][base.mask[0]], base.tokens[0][base.mask[0]])


@pytest.mark.parametrize("arch", ARCHS)
def test_encode_texts_equals_encoding_each_text_list_whole(encoders, arch):
    """A VL Single set's encoding (one vision pass for the two-tower models, whole encodings for
    PaliGemma's cross-attending prefix) is what encoding each variant whole gives."""
    enc = encoders[arch]
    views, texts, state = _inputs()
    variants = [texts, ["avoid the green mug", "grasp the red cube"]]
    shared = enc.encode_texts(views, variants, state)
    assert len(shared) == 2
    for got, variant in zip(shared, variants, strict=True):
        whole = enc.encode(views, variant, state)
        np.testing.assert_allclose(got.tokens, whole.tokens, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(got.mask, whole.mask)
    assert not np.allclose(shared[0].tokens[0], shared[1].tokens[0])


@pytest.mark.parametrize("arch", ARCHS)
def test_pooling_of_real_latents(encoders, arch):
    enc = encoders[arch]
    out = enc.encode(*_inputs())
    by_hand = np.stack([out.tokens[b][out.mask[b]].mean(axis=0) for b in range(B)])
    np.testing.assert_allclose(np.asarray(mean_pool(out.tokens, out.mask)), by_hand, rtol=1e-5, atol=1e-5)

    pool = AttentionPooling(num_queries=2, num_heads=4)
    params = pool.init(jax.random.PRNGKey(0), out.tokens, out.mask)
    z = pool.apply(params, out.tokens, out.mask)
    assert z.shape == (B, 2 * enc.token_dim)
    garbage = np.where(out.mask[..., None], out.tokens, np.float32(1e6))
    np.testing.assert_allclose(np.asarray(pool.apply(params, garbage, out.mask)), np.asarray(z), rtol=1e-6)


def test_paligemma_prompt_layout_is_pi05_like(encoders):
    enc = encoders["paligemma"]
    views, texts, state = _inputs()
    out = enc.encode(views, texts, state)
    bins = discretize_state(state[0])
    prompt = build_prompt("pick up the cube", texts[0], bins, action_cue=True)
    assert prompt == (
        "Task: pick up the cube. Safety constraint: avoid the red cube, State: "
        + " ".join(str(b) for b in bins) + ";\nAction: "
    )
    ids = [BOS, *enc.tokenizer(prompt, add_special_tokens=False)["input_ids"]]
    assert out.mask[0].sum() == V * enc.tokens_per_view + len(ids)
    assert UNK not in ids  # every word of the layout is in the tiny vocabulary


def test_discretize_state_matches_openpi_bins():
    state = np.array([[-1.0, -0.999, 0.0, 0.999, 1.0, 5.0, -5.0]])
    bins = discretize_state(state)
    np.testing.assert_array_equal(bins, [[0, 0, 128, 255, 255, 255, 0]])
    np.testing.assert_array_equal(
        discretize_state(np.array([[0.3]])), np.digitize([[0.3]], np.linspace(-1, 1, 257)[:-1]) - 1
    )


def test_non_finite_state_row_gives_nan_tokens(encoders):
    enc = encoders["siglip"]
    views, texts, state = _inputs()
    state[1, 2] = np.nan
    out = enc.encode(views, texts, state)
    assert np.all(np.isnan(out.tokens[1])) and np.all(np.isfinite(out.tokens[0]))


def test_weights_hash_stable_and_changes_with_weights(tiny_dirs, encoders, tmp_path):
    from safetensors.numpy import load_file, save_file

    source = tiny_dirs["siglip"]
    assert encoders["siglip"].weights_hash == directory_hash(source)
    copy = shutil.copytree(source, tmp_path / "copy")
    again = make_encoder(f"hf:{copy}", task_instruction="pick up the cube", device="cpu")
    assert again.weights_hash == encoders["siglip"].weights_hash
    views, texts, state = _inputs()
    np.testing.assert_array_equal(again.encode(views, texts, state).tokens, encoders["siglip"].encode(views, texts, state).tokens)

    weights = load_file(str(copy / "model.safetensors"))
    name = sorted(weights)[0]
    weights[name] = weights[name] + 0.01
    save_file(weights, str(copy / "model.safetensors"), metadata={"format": "pt"})
    assert directory_hash(str(copy)) != encoders["siglip"].weights_hash


# -- errors ----------------------------------------------------------------------------------------


def _one_line_error(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message.strip()
    return message


@pytest.mark.parametrize("spec", ["resnet", "hf", "clip:/x", 3])
def test_unknown_spec_lists_accepted(spec):
    with pytest.raises(ValueError) as excinfo:
        make_encoder(spec)
    message = _one_line_error(excinfo)
    assert all(form in message for form in ENCODER_SPECS)


# The default/embedded specs load the shipped encoder: tests/test_default_encoder.py.


def test_bad_directories_are_clear_errors(tiny_dirs, tmp_path, no_network):
    with pytest.raises(ValueError, match="none given"):
        make_encoder("hf:")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_encoder(f"hf:{tmp_path / 'nowhere'}")
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        make_encoder(f"hf:{tmp_path / 'file'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        make_encoder(f"hf:{tmp_path / 'empty'}")

    bert = shutil.copytree(tiny_dirs["clip"], tmp_path / "bert")
    (bert / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(ValueError, match="model_type='bert' is not supported; accepted: siglip, clip, paligemma"):
        make_encoder(f"hf:{bert}")

    no_weights = shutil.copytree(tiny_dirs["clip"], tmp_path / "no_weights")
    os.remove(no_weights / "model.safetensors")
    with pytest.raises(FileNotFoundError, match="no weights"):
        make_encoder(f"hf:{no_weights}")

    no_tokenizer = shutil.copytree(tiny_dirs["paligemma"], tmp_path / "no_tokenizer")
    for name in ("tokenizer.json", "tokenizer_config.json"):
        os.remove(no_tokenizer / name)
    with pytest.raises(OSError, match="cannot load the tokenizer from") as excinfo:
        make_encoder(f"hf:{no_tokenizer}")
    _one_line_error(excinfo)

    corrupt = shutil.copytree(tiny_dirs["siglip"], tmp_path / "corrupt")
    weights = (corrupt / "model.safetensors").read_bytes()
    (corrupt / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    with pytest.raises(OSError, match="cannot load the model from") as excinfo:
        make_encoder(f"hf:{corrupt}")
    _one_line_error(excinfo)

    no_processor = shutil.copytree(tiny_dirs["siglip"], tmp_path / "no_processor")
    os.remove(no_processor / "preprocessor_config.json")
    with pytest.raises(OSError, match="cannot load the image processor from") as excinfo:
        make_encoder(f"hf:{no_processor}")
    _one_line_error(excinfo)


def test_loading_never_touches_the_network(tiny_dirs, no_network):
    enc = make_encoder(f"hf:{tiny_dirs['clip']}", device="cpu")
    assert enc.encode(*_inputs()).tokens.shape[0] == B
    assert os.environ["HF_HUB_OFFLINE"] == "1" and os.environ["TRANSFORMERS_OFFLINE"] == "1"


def test_bad_inputs_name_the_shapes(encoders):
    enc = encoders["clip"]
    views, texts, state = _inputs()
    cases = [
        ((views.astype(np.float32), texts, state), "views must be uint8.*dtype float32"),
        ((views[:, 0], texts, state), r"views must be uint8 \[B, V, H, W, 3\], got shape \(2, 24, 24, 3\)"),
        ((views[..., :1], texts, state), r"got shape \(2, 2, 24, 24, 1\)"),
        ((views, texts[:1], state), r"batch sizes differ: robot_state \(2, 4\), views \(2, 2, 24, 24, 3\), texts \(1,\)"),
        ((views, "avoid the cube", state), "texts must be a sequence of B strings"),
        ((views, [1, 2], state), "texts must all be str"),
        ((views, texts, state[0]), r"robot_state must be float \[B, S\]"),
        ((views[:1], texts, state), "batch sizes differ"),
        ((None, texts, state), "views are required"),
    ]
    for args, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            enc.encode(*args)


def test_too_long_prompt_is_an_error_not_truncated(tiny_dirs):
    enc = make_encoder(f"hf:{tiny_dirs['siglip']}", max_text_tokens=8, device="cpu")
    with pytest.raises(ValueError, match="more than max_text_tokens=8"):
        enc.encode(*_inputs())
    with pytest.raises(ValueError, match=r"max_text_tokens=100 must be an integer in \[1, 64\]"):
        make_encoder(f"hf:{tiny_dirs['siglip']}", max_text_tokens=100)


# -- gt ---------------------------------------------------------------------------------------------


def test_gt_encoder_passes_the_observation_through():
    obs = np.random.default_rng(1).normal(size=(3, 7)).astype(np.float32)
    enc = make_encoder("gt", observation_size=7)
    assert enc.needs_views is False and enc.token_dim == 7 and enc.num_tokens(2) == 1
    out = enc.encode(None, None, obs)
    assert out.tokens.shape == (3, 1, 7) and out.mask.all()
    np.testing.assert_array_equal(np.asarray(mean_pool(out.tokens, out.mask)), obs)
    views = np.zeros((3, 2, 8, 8, 3), np.uint8)
    np.testing.assert_array_equal(enc.encode(views, ["a", "b", "c"], obs).tokens, out.tokens)
    with pytest.raises(ValueError, match=r"expected \[B, 9\]"):
        make_encoder("gt", observation_size=9).encode(None, None, obs)
    with pytest.raises(ValueError, match="batch sizes differ"):
        enc.encode(views[:2], None, obs)
    with pytest.raises(ValueError, match="observation_size"):
        make_encoder("gt").token_dim


# -- pooling ----------------------------------------------------------------------------------------


def test_mean_pool_and_all_masked_rows():
    tokens = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)
    mask = np.array([[True, False, True], [False, True, False]])
    np.testing.assert_allclose(mean_pool(tokens, mask), [[2.0, 3.0], [8.0, 9.0]])
    empty = np.array([[True, False, True], [False, False, False]])
    with pytest.raises(ValueError, match=r"rows \[1\] have no unmasked token"):
        mean_pool(tokens, empty)
    jitted = jax.jit(mean_pool)(tokens, empty)
    np.testing.assert_allclose(jitted, [[2.0, 3.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match=r"tokens \[B, T, D\] and mask \[B, T\]"):
        mean_pool(tokens, mask[:, :2])


def test_attention_pooling_masks_padding_and_trains():
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(3, 5, 8)).astype(np.float32)
    mask = np.array([[1, 1, 1, 0, 0], [1, 0, 1, 0, 1], [0, 0, 0, 0, 0]], dtype=bool)
    pool = make_pooling("attention", num_queries=2, num_heads=2, out_dim=6)
    params = pool.init(jax.random.PRNGKey(0), tokens, mask)
    z = pool.apply(params, tokens, mask)
    assert z.shape == (3, 12)
    padded = np.where(mask[..., None], tokens, np.nan).astype(np.float32)  # even NaN padding
    np.testing.assert_allclose(pool.apply(params, padded, mask), z, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(z[2]), 0.0)  # all-masked row: zero, not NaN
    shorter = pool.apply(params, tokens[:1, :3], mask[:1, :3])  # dropping the padding entirely
    np.testing.assert_allclose(shorter, z[:1], rtol=1e-5, atol=1e-6)

    def loss(p):
        return jnp.sum(pool.apply(p, tokens, mask) ** 2)

    grads = jax.grad(loss)(params)
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.all(np.isfinite(g)) for g in leaves)
    assert np.any(np.asarray(grads["params"]["queries"]) != 0)


def test_pooling_names():
    assert POOLINGS == ("mean", "attention", "modality")
    assert make_pooling("mean").apply({}, np.ones((1, 2, 3), np.float32), np.ones((1, 2), bool)).shape == (1, 3)
    with pytest.raises(ValueError, match="pooling='max' is not one of mean, attention, modality"):
        make_pooling("max")
    with pytest.raises(ValueError, match="modality pooling needs the encoder's token segments"):
        make_pooling("modality")


@pytest.mark.parametrize("arch", ARCHS)
def test_modality_pooling_is_a_mean_per_segment_that_recovers_the_mean(encoders, arch):
    enc = encoders[arch]
    views, texts, state = _inputs()
    out = enc.encode(views, texts, state)
    segments = enc.token_segments(views.shape[1])
    assert [name for name, _ in segments] == ["image", "text"] and sum(c for _, c in segments) == out.tokens.shape[1]
    counts = [c for _, c in segments]
    z = np.asarray(make_pooling("modality", segments=counts).apply({}, out.tokens, out.mask))
    assert z.shape == (B, len(segments) * enc.token_dim)
    np.testing.assert_allclose(z, filter_input(out.tokens, out.mask, "modality", counts), rtol=1e-6)
    start = 0
    for k, count in enumerate(counts):  # each segment's own masked mean, by hand
        part, keep = out.tokens[:, start:start + count], out.mask[:, start:start + count]
        by_hand = np.stack([part[b][keep[b]].mean(axis=0) for b in range(B)])
        np.testing.assert_allclose(z[:, k * enc.token_dim:(k + 1) * enc.token_dim], by_hand, rtol=1e-5, atol=1e-5)
        start += count
    # the paper's mean is the segments' means weighted by their real token counts
    real = np.stack([out.mask[:, a:a + c].sum(axis=1) for a, c in zip(np.cumsum([0, *counts[:-1]]), counts)], 1)
    weighted = np.einsum("bs,bsd->bd", real, z.reshape(B, len(counts), -1)) / real.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(weighted, np.asarray(mean_pool(out.tokens, out.mask)), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="must be positive token counts summing to T"):
        filter_input(out.tokens, out.mask, "modality", [counts[0], counts[1] - 1])
    with pytest.raises(ValueError, match="modality pooling needs the encoder's token segments"):
        filter_input(out.tokens, out.mask, "modality")
