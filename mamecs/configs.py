"""Typed configs of a training run, one dataclass per Hydra config group.

Hydra composes the YAML files of ``conf/`` onto these schemas: a key that is not a field is
rejected by name when the config is composed, and ``__post_init__`` checks every range before
anything is built. Builders then receive these plain values; no module reads the config tree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.kernels import BACKENDS
from mamecs.modules.precision import PRECISIONS

PRESETS = ("explore4", "explore16")


def _need(ok: bool, key: str, value: Any, rule: str) -> None:
    if not ok:
        raise ValueError(f"{key}={value!r}: {rule}")


def _positive(section: str, obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        _need(
            isinstance(value, int | float) and math.isfinite(value) and value > 0,
            f"{section}.{name}",
            value,
            "must be > 0",
        )


@dataclass
class EnvConfig:
    preset: str = "explore4"
    num_envs: int = 12  # the paper's 12 collection threads
    overrides: dict[str, Any] = field(default_factory=dict)  # keys of ExplorationConfig
    backend: str = "auto"  # the step's code: auto (numba on a CPU), torch or numba

    def __post_init__(self) -> None:
        _need(self.preset in PRESETS, "env.preset", self.preset, f"must be one of {PRESETS}")
        _positive("env", self, "num_envs")
        _need(self.backend in BACKENDS, "env.backend", self.backend, f"must be one of {BACKENDS}")

    def exploration_config(self) -> ExplorationConfig:
        return getattr(ExplorationConfig, self.preset)(**dict(self.overrides))


@dataclass
class AlgorithmConfig:
    name: str = "mamecs"
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    gamma: float = 0.99
    alpha: float = 0.2  # SAC temperature, fixed (paper §4.3) unless auto_alpha
    auto_alpha: bool = False
    batch_size: int = 1024
    updates_per_batch: int = 4
    buffer_size: int = 200_000
    tau: float = 0.005  # target networks' Polyak rate
    max_grad_norm: float = 10.0  # MAAC clips gradients; <= 0 turns clipping off
    reward_scale: float = 1.0
    warmup_frames: int = 7_200  # random-policy frames before the first update

    def __post_init__(self) -> None:
        _need(self.name == "mamecs", "algorithm.name", self.name, "only 'mamecs' is available")
        _positive(
            "algorithm", self, "lr_actor", "lr_critic", "alpha", "batch_size",
            "updates_per_batch", "buffer_size", "tau", "reward_scale",
        )  # fmt: skip
        _need(0.0 <= self.gamma < 1.0, "algorithm.gamma", self.gamma, "must be in [0, 1)")
        _need(self.tau <= 1.0, "algorithm.tau", self.tau, "must be in (0, 1]")
        _need(
            self.warmup_frames >= 0, "algorithm.warmup_frames", self.warmup_frames, "must be >= 0"
        )
        _need(
            self.batch_size <= self.buffer_size,
            "algorithm.batch_size",
            self.batch_size,
            f"must be <= algorithm.buffer_size ({self.buffer_size})",
        )


@dataclass
class CriticConfig:
    name: str = "attention"
    hidden_dim: int = 128
    n_heads: int = 4
    shared_encoders: bool = True
    grad_scale_shared: bool = True  # MAAC's 1/N scaling of the shared modules' gradients
    attention_logit_reg: float = 1e-3  # MAAC's penalty on squared attention logits
    # The critic's products: bfloat16 mixed precision on a CPU with AMX (auto), or as named.
    precision: str = "auto"

    def __post_init__(self) -> None:
        _need(self.name == "attention", "critic.name", self.name, "only 'attention' is available")
        _need(
            self.precision in PRECISIONS,
            "critic.precision",
            self.precision,
            f"must be one of {PRECISIONS}",
        )
        _positive("critic", self, "hidden_dim", "n_heads")
        _need(
            self.hidden_dim % self.n_heads == 0,
            "critic.n_heads",
            self.n_heads,
            f"must divide critic.hidden_dim ({self.hidden_dim})",
        )
        _need(
            self.attention_logit_reg >= 0,
            "critic.attention_logit_reg",
            self.attention_logit_reg,
            "must be >= 0",
        )


@dataclass
class PolicyConfig:
    hidden_dim: int = 128
    shared: bool = True  # one policy network for every agent slot

    def __post_init__(self) -> None:
        _positive("policy", self, "hidden_dim")


@dataclass
class CollectorConfig:
    frames_per_batch: int = 720  # one 60-step episode of each of the 12 environments

    def __post_init__(self) -> None:
        _positive("collector", self, "frames_per_batch")


@dataclass
class LoggerConfig:
    backend: str = "csv"  # metrics.csv always; "wandb" adds a wandb run
    wandb_mode: str = "offline"  # online once the user has logged in
    project: str = "mamecs"
    log_every_batches: int = 10

    def __post_init__(self) -> None:
        _need(self.backend in ("csv", "wandb"), "logger.backend", self.backend, "csv or wandb")
        _need(
            self.wandb_mode in ("offline", "online", "disabled"),
            "logger.wandb_mode",
            self.wandb_mode,
            "offline, online or disabled",
        )
        _positive("logger", self, "log_every_batches")


@dataclass
class EvaluationConfig:
    interval_frames: int = 144_000
    episodes: int = 48
    seed: int = 1_000_003  # evaluation episodes use their own seeds, never the training ones

    def __post_init__(self) -> None:
        _positive("evaluation", self, "interval_frames", "episodes")


@dataclass
class CheckpointConfig:
    interval_frames: int = 144_000

    def __post_init__(self) -> None:
        _positive("checkpoint", self, "interval_frames")


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    seed: int = 0
    device: str = "cpu"
    total_frames: int = 2_160_000  # 3000 batches of 12 episodes: ~36k episodes
    resume: str | None = None  # a run directory to continue
    threads: int = 0  # torch's and the env kernels' threads; 0 keeps their defaults

    def __post_init__(self) -> None:
        _positive("", self, "total_frames")
        _need(
            self.collector.frames_per_batch % self.env.num_envs == 0,
            "collector.frames_per_batch",
            self.collector.frames_per_batch,
            f"must be a multiple of env.num_envs ({self.env.num_envs})",
        )
        _need(self.threads >= 0, "threads", self.threads, "must be >= 0")
        self.env.exploration_config()  # names any bad env.overrides key now


@dataclass
class EvalConfig:
    """``mamecs-eval``: greedy episodes of a checkpoint on fresh seeds."""

    checkpoint: str = "???"
    episodes: int = 1000
    output: str | None = None
    seed: int = 2_000_003
    num_envs: int = 100
    device: str = "cpu"
    backend: str = "auto"  # the env step's code, as env.backend

    def __post_init__(self) -> None:
        _positive("", self, "episodes", "num_envs")
        _need(self.backend in BACKENDS, "backend", self.backend, f"must be one of {BACKENDS}")


def register_configs() -> None:
    store = ConfigStore.instance()
    store.store(name="train_schema", node=TrainConfig)
    store.store(name="eval_schema", node=EvalConfig)
