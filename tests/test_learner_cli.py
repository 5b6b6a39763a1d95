import mjx_hj  # noqa: F401

import dataclasses
import json
import os

import pytest

from mjx_hj.cli import build_parser, main
from mjx_hj.train import TrainConfig, load
from mjx_hj.train.config import SWEEPABLE

# The program shape of tests/test_learner.py, so a shared process reuses its compilation.
SHAPE = [
    "--num-envs", "64", "--collect-steps", "16", "--grad-steps", "128", "--batch-size", "128",
    "--buffer-capacity", "100000", "--hidden-size", "64", "--depth", "2",
]


def test_config_defaults_are_the_papers_table_and_round_trip_json():
    config = TrainConfig()
    paper = dict(actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4, tau=0.005, init_alpha=0.2, log_alpha_min=-8.0,
                 grad_clip_norm=10.0, cost_scale=0.1, hidden_size=512, depth=4, batch_size=512,
                 buffer_capacity=10**6, seed=7)
    assert {k: getattr(config, k) for k in paper} == paper
    schedule = config.schedule
    assert float(schedule(0.0)) == pytest.approx(0.5) and float(schedule(1.0)) == pytest.approx(0.99)
    assert float(config.hyper(7).target_entropy) == -3.5 and float(config.hyper(3).target_entropy) == -1.5
    assert config.replay_ratio == pytest.approx(8.0)
    tweaked = dataclasses.replace(config, single_constraints=(0, 2), filter_kind="single", total_env_steps=10**6)
    assert TrainConfig.from_json(tweaked.to_json()) == tweaked
    assert tweaked.num_epochs == 31  # ceil(1e6 / (2048 * 16))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(filter_kind="both"), "filter_kind 'both' is not one of ['general', 'single']"),
        (dict(discount="cosine:1"), "unknown discount schedule 'cosine'"),
        (dict(behaviour_nominal=0.8, behaviour_actor=0.5), "exceeds 1"),
        (dict(num_envs=0), "num_envs=0 is outside the accepted range [1, inf)"),
        (dict(single_constraints=(0,)), "only meaningful with filter_kind='single'"),
    ],
)
def test_config_errors_name_the_bad_value(change, message):
    with pytest.raises(ValueError) as err:
        TrainConfig(**change)
    assert message in str(err.value)
    with pytest.raises(ValueError, match="unknown TrainConfig fields \\['gama'\\]"):
        TrainConfig.from_dict({"gama": 0.9})


def test_cli_has_an_option_for_every_hyperparameter():
    parser = build_parser()
    args = parser.parse_args(["train", "--task", "toy", "--out", "x"])
    for field in dataclasses.fields(TrainConfig):
        if field.name not in ("task", "obs_mode", "filter_kind"):
            assert getattr(args, field.name) == field.default, field.name
    args = parser.parse_args(["train", "--task", "toy", "--out", "x", "--critic-lr", "1e-3",
                              "--single-constraints", "0,2", "--filter", "single", "--target-entropy", "-2"])
    assert (args.critic_lr, args.single_constraints, args.filter, args.target_entropy) == (1e-3, (0, 2), "single", -2.0)


def test_cli_train_toy_then_resume_and_errors(tmp_path, capsys):
    out = str(tmp_path / "run")
    argv = ["train", "--task", "toy", "--out", out, "--epochs", "2", "--quiet", *SHAPE]
    assert main(argv) == 0
    trained = load(os.path.join(out, "filter"), task="toy", obs_mode="toy", kind="general")
    assert json.loads(trained.spec.config_json)["epochs"] == 2
    assert main(argv) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
    assert main(argv + ["--resume", "--critic-lr", "0.001"]) == 2
    assert "critic_lr: 0.0003 != 0.001" in capsys.readouterr().err
    assert main(argv + ["--resume"]) == 0  # complete already: nothing left to do
    assert main(["train", "--task", "nope", "--out", out]) == 2
    assert "'nope'" in capsys.readouterr().err
    assert main(["train", "--task", "toy", "--obs", "vl", "--out", out]) == 2
    assert "task 'toy' has no camera views to encode" in capsys.readouterr().err


def test_cli_bench_learner_json(capsys):
    argv = ["bench", "learner", "--task", "toy", "--json", "--repeats", "1", *SHAPE]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["mlp"] == "2x64" and result["batch_size"] == 128 and result["backend"] == "cpu"
    assert result["grad_steps_per_s"] > 0 and result["training_env_steps_per_s"] > 0


@pytest.mark.slow
def test_cli_sweep_writes_a_comparison_table(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--task", "toy", "--out", str(out), "--epochs", "2", "--quiet", "--eval-episodes", "32",
            "--vary", "discount=constant:0.9,linear:0.5:0.99", *SHAPE]
    assert main(argv) == 0
    table = json.loads((out / "sweep.json").read_text())
    assert [row["label"] for row in table["rows"]] == ["discount=constant:0.9", "discount=linear:0.5:0.99"]
    for row in table["rows"]:
        assert 0.0 <= row["filtered_failure_rate"] <= 1.0 and 0.0 <= row["intervention_rate"] <= 1.0
        assert row["nominal_failure_rate"] == table["rows"][0]["nominal_failure_rate"]  # same episodes
    assert "| variant | label |" in (out / "sweep.md").read_text()
    assert sorted(os.listdir(out / "filters")) == ["variant_0", "variant_1"]
    assert main(["sweep", "--task", "toy", "--out", str(out), "--vary", "depth=1,2"]) == 2
    assert f"sweepable fields are {list(SWEEPABLE)}" in capsys.readouterr().err
