"""The ``hf`` VLM judge (mjx_hj.vlm.hf_backend) on a REAL tiny transformers VLM: a LLaVA (CLIP vision
tower, 1-layer Llama text model, hidden 32, random weights) with an offline WordLevel tokenizer, the
real CLIP image processor and a chat template, saved with ``save_pretrained`` and loaded from its
directory through ``mjx-hj vlm-eval --backend hf --model-dir`` on frames of the shipped sample
(docs/dataset_sample). Random weights answer garbage: every answer is a parse failure after exactly
one retry, greedy decoding makes the run repeat exactly, the cache makes a repeat generate nothing,
and bad directories are one-line errors naming them. Socket connects are refused throughout."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import mjx_hj  # noqa: F401  (XLA flags before jax)
from mjx_hj import dataset
from mjx_hj.cli import main
from mjx_hj.vlm import harness
from mjx_hj.vlm.backends import make_judge
from mjx_hj.vlm.parser import REMINDER

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

SAMPLE = Path(__file__).resolve().parents[1] / "docs" / "dataset_sample"
# Words of the prompts (the rest maps to <unk>): the model's garbage is made of these.
WORDS = ["<pad>", "<unk>", "<s>", "</s>", "<image>", "USER", "ASSISTANT", ":"] + \
    "Safety constraint failure not_failure label_raw confidence the a of robot arm object".split()
VOCAB = {w: i for i, w in enumerate(WORDS)}
IMAGE = VOCAB["<image>"]
TEMPLATE = ("{% for m in messages %}{{ m['role'].upper() }} : {% for c in m['content'] %}"
            "{% if c['type'] == 'image' %}<image> {% else %}{{ c['text'] }} {% endif %}{% endfor %}{% endfor %}"
            "{% if add_generation_prompt %}ASSISTANT : {% endif %}")


def build_tiny_llava(directory: Path) -> Path:
    """A random-weight LLaVA + tokenizer + processor (with chat template) saved in ``directory``."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers

    tok = Tokenizer(models.WordLevel(VOCAB, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tok.decoder = decoders.WordPiece(prefix="##")  # words joined by spaces
    tokenizer = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<s>", eos_token="</s>",
        extra_special_tokens={"image_token": "<image>"})
    vision = transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                           num_attention_heads=4, image_size=32, patch_size=8)
    text = dict(model_type="llama", vocab_size=len(VOCAB), hidden_size=32, intermediate_size=64,
                num_hidden_layers=1, num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=4096,
                pad_token_id=VOCAB["<pad>"], bos_token_id=VOCAB["<s>"], eos_token_id=VOCAB["</s>"])
    torch.manual_seed(0)
    config = transformers.LlavaConfig(vision_config=vision, text_config=text, image_token_index=IMAGE,
                                      vision_feature_select_strategy="default", vision_feature_layer=-1)
    model = transformers.LlavaForConditionalGeneration(config)
    processor = transformers.LlavaProcessor(
        image_processor=transformers.CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}),
        tokenizer=tokenizer, patch_size=8, vision_feature_select_strategy="default", num_additional_image_tokens=1,
        chat_template=TEMPLATE)
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_tiny_llava(tmp_path_factory.mktemp("vlm") / "tiny-llava")




def _results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def test_random_vlm_answers_are_parse_failures_after_one_retry_and_repeat_exactly(model_dir, tmp_path, no_network):
    argv = ["vlm-eval", "--dataset", str(SAMPLE), "--technique", "single", "--backend", "hf",
            "--model-dir", str(model_dir), "--max-new-tokens", "6", "--n-fail", "2", "--n-nonfail", "1",
            "--concurrency", "2", "--cache", str(tmp_path / "cache")]
    assert main(argv + ["--out", str(tmp_path / "a")]) == 0
    a = _results(tmp_path / "a")
    m = a["metrics"]
    assert (m["n"], m["parse_failures"], m["retries"], m["request_errors"]) == (3, 3, 3, 0), m
    assert a["judge"] == "hf:tiny-llava" and a["stats"] == {"generations": 6, "cache_hits": 0}
    for row in a["rows"]:
        assert row["retried"] and row["parse_failure"] and row["answer"] is None and len(row["raw"]) == 2, row
        assert len(row["parse_errors"]) == 2
    # the 6 answers were generated from 6 different prompts (3 frames, each asked again with the reminder)
    assert len(list((tmp_path / "cache").rglob("*.json"))) == 6
    assert any(r["raw"][0].strip() for r in a["rows"]), "the model generated nothing at all"

    # Greedy decoding: a fresh judge without the cache answers exactly the same.
    judge = make_judge("hf", model_dir=str(model_dir), max_new_tokens=6)
    b = harness.run_eval(SAMPLE, "single", judge, tmp_path / "b", n_fail=2, n_nonfail=1, concurrency=1)
    assert [r["raw"] for r in b["rows"]] == [r["raw"] for r in a["rows"]]
    assert b["stats"] == {"generations": 6, "cache_hits": 0}
    # The same prompt with the reminder is another prompt: the retry is a real second generation.
    ds = dataset.open(SAMPLE)
    item = harness.sample("single", harness.frame_records(ds), n_fail=2, n_nonfail=1)[0]
    images = harness.DatasetImages(ds)(item)
    assert judge.answer(item.prompt() + REMINDER, images) == a["rows"][0]["raw"][1]

    # A repeat through the cache generates nothing and records the same answers.
    assert main(argv + ["--out", str(tmp_path / "c")]) == 0
    c = _results(tmp_path / "c")
    assert c["stats"] == {"generations": 0, "cache_hits": 6}
    assert c["rows"] == a["rows"] and c["metrics"] == a["metrics"]


def test_bad_model_directories_are_one_line_errors_naming_them(model_dir, tmp_path, capsys, no_network):
    def error(model_dir_arg: list[str]) -> str:
        rc = main(["vlm-eval", "--dataset", str(SAMPLE), "--technique", "single", "--backend", "hf",
                   "--out", str(tmp_path / "out"), *model_dir_arg])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1, err
        return err

    missing = tmp_path / "no-such-model"
    assert f"--model-dir '{missing}' does not exist" in error(["--model-dir", str(missing)])
    assert "needs --model-dir DIR" in error([])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert f"--model-dir '{empty}' is not a transformers model: it has no config.json" in error(["--model-dir", str(empty)])
    no_weights = tmp_path / "no-weights"
    no_weights.mkdir()
    (no_weights / "config.json").write_text((model_dir / "config.json").read_text())
    assert f"--model-dir '{no_weights}' has no weights" in error(["--model-dir", str(no_weights)])
    assert "--max-new-tokens 0 must be an integer >= 1" in error(["--model-dir", str(model_dir), "--max-new-tokens", "0"])
    assert "--device 'tpu' is not one of ['auto', 'cpu', 'cuda']" in error(["--model-dir", str(model_dir), "--device", "tpu"])
    assert not (tmp_path / "out").exists()
