"""The trainer end to end: config validation, checkpoints, resume, divergence, evaluation."""

import json
import math

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError, ValidationError
from PIL import Image

from mamecs import train as train_module
from mamecs.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mamecs.configs import (
    AlgorithmConfig,
    CheckpointConfig,
    CollectorConfig,
    CriticConfig,
    EnvConfig,
    EvaluationConfig,
    TrainConfig,
)
from mamecs.evaluate import evaluate_checkpoint
from mamecs.metrics_log import read_metrics
from mamecs.train import CONF_DIR, TrainingDiverged, to_train_config, train


def tiny_config(**top) -> TrainConfig:
    """A run of a few seconds: 4 envs, a coarse raster, small batches."""
    defaults = dict(
        env=EnvConfig(num_envs=4, overrides={"raster_resolution": 64}),
        collector=CollectorConfig(frames_per_batch=240),
        algorithm=AlgorithmConfig(batch_size=128, warmup_frames=240, buffer_size=5000),
        critic=CriticConfig(hidden_dim=32, n_heads=2),
        evaluation=EvaluationConfig(interval_frames=480, episodes=4),
        checkpoint=CheckpointConfig(interval_frames=480),
        total_frames=960,
    )
    defaults.update(top)
    return TrainConfig(**defaults)


def compose_config(*overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_default_config_composes_to_the_papers_hyperparameters():
    cfg = to_train_config(compose_config())
    assert cfg.algorithm.lr_actor == cfg.algorithm.lr_critic == 1e-3
    assert cfg.algorithm.gamma == 0.99 and cfg.algorithm.alpha == 0.2
    assert cfg.algorithm.batch_size == 1024 and cfg.algorithm.updates_per_batch == 4
    assert cfg.critic.hidden_dim == 128 and cfg.critic.n_heads == 4
    assert cfg.critic.precision == "auto"
    assert cfg.env.preset == "explore4"
    assert to_train_config(compose_config("env=explore16")).env.preset == "explore16"


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        (["algorithm.lr_actor=-0.1"], "algorithm.lr_actor"),
        (["critic.n_heads=3"], "critic.n_heads"),
        (["algorithm.batch_size=4096", "algorithm.buffer_size=1000"], "algorithm.batch_size"),
        (["algorithm.gamma=1.5"], "algorithm.gamma"),
        (["+env.overrides.lifetime=0"], "lifetime"),
        (["+env.overrides.lifetme=10"], "lifetme"),
        (["env.backend=jit"], "env.backend"),
        (["critic.precision=fp16"], "critic.precision"),
    ],
)
def test_out_of_range_values_are_rejected_by_name(overrides, name):
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        to_train_config(compose_config(*overrides))


def test_the_env_backend_reaches_the_training_env():
    from mamecs.builders import build_training_env

    for backend in ("torch", "numba"):
        cfg = to_train_config(compose_config(f"env.backend={backend}", "env.num_envs=2"))
        assert build_training_env(cfg.env, seed=0).backend == backend


def test_unknown_keys_are_rejected_by_name():
    with pytest.raises(
        (ConfigCompositionException, ConfigKeyError, ValidationError), match="lr_acter"
    ):
        compose_config("algorithm.lr_acter=0.1")


def test_checkpoints_load_safely_and_refuse_other_versions(tmp_path):
    path = save_checkpoint(
        tmp_path / "c.pt", {"frames": 3, "w": torch.ones(2)}, {"env": {"preset": "x"}}
    )
    state = load_checkpoint(path)
    assert state["frames"] == 3 and state["config"] == {"env": {"preset": "x"}}
    record = torch.load(path, weights_only=True)
    record["format_version"] = 999
    torch.save(record, path)
    with pytest.raises(CheckpointError, match="format 999"):
        load_checkpoint(path)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(tmp_path / "bad.pt")


def test_train_resume_evaluate_and_record(tmp_path, recorder):
    run = tmp_path / "run"
    train(tiny_config(), run)
    rows = read_metrics(run / "metrics.csv")
    assert rows[-1]["frames"] == 960
    assert rows[-1]["eval/exploration_rate"] is not None
    assert all(math.isfinite(r["loss_critic"]) for r in rows if r["loss_critic"] is not None)
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["frames"] == 960

    # Resuming with a longer budget continues from the checkpoint's frame count; the critic's
    # precision is how it computes, not what it is, so it may change on resume.
    resumed = tiny_config(
        critic=CriticConfig(hidden_dim=32, n_heads=2, precision="float32"),
        total_frames=1440,
        resume=str(run),
    )
    train(resumed, tmp_path / "ignored")
    rows = read_metrics(run / "metrics.csv")
    assert rows[-1]["frames"] == 1440
    assert load_checkpoint(run / "checkpoints" / "last.pt")["updates"] > state["updates"]

    # A checkpoint of another network is refused, naming what differs.
    other = tiny_config(
        critic=CriticConfig(hidden_dim=64, n_heads=2), total_frames=2000, resume=str(run)
    )
    with pytest.raises(CheckpointError, match="critic"):
        train(other, tmp_path / "ignored")

    gif = recorder.main(
        ["--checkpoint", str(run / "checkpoints" / "last.pt"), "--size", "48", "--output",
         str(tmp_path / "trained.gif")]
    )  # fmt: skip
    with Image.open(gif) as frames:
        assert frames.n_frames == tiny_config().env.exploration_config().max_steps + 1

    summary = evaluate_checkpoint(run / "checkpoints" / "last.pt", episodes=6, num_envs=3)
    for key in ("exploration_rate", "collisions", "obstacle_collisions", "reward"):
        assert set(summary[key]) == {"mean", "std"}
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["episodes"] == 6
    json.dumps(summary)


def test_a_nan_loss_stops_the_run_after_saving(tmp_path, monkeypatch):
    original = train_module.build_learner

    def poisoned(*args, **kwargs):
        learner = original(*args, **kwargs)
        forward = learner.loss.forward

        def nan_critic(td):
            out = forward(td)
            out["loss_critic"] = out["loss_critic"] * math.nan
            return out

        learner.loss.forward = nan_critic
        return learner

    monkeypatch.setattr(train_module, "build_learner", poisoned)
    with pytest.raises(TrainingDiverged, match=r"loss_critic .* update 0"):
        train(tiny_config(), tmp_path / "run")
    assert (tmp_path / "run" / "checkpoints" / "diverged.pt").is_file()
