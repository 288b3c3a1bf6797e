"""Builders: plain config values in, environment / modules / loss out (config -> builders ->
env, modules, loss -> trainer). Nothing here reads the Hydra tree; nothing downstream does."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mamecs.checkpoint import load_checkpoint
from mamecs.configs import (
    AlgorithmConfig,
    CollectorConfig,
    CriticConfig,
    EnvConfig,
    PolicyConfig,
    TrainConfig,
)
from mamecs.envs import ExplorationConfig, ExplorationEnv
from mamecs.losses import MAMECSLoss
from mamecs.modules import AttentionCritic, make_actor, make_policy_network


@dataclass
class Learner:
    """What the trainer optimises and what the collector and the evaluator act with."""

    loss: MAMECSLoss
    actor: nn.Module  # samples ("agents", "action"); greedy under DETERMINISTIC
    actor_parameters: list[nn.Parameter]
    critic_parameters: list[nn.Parameter]


def build_training_env(
    cfg: EnvConfig, seed: int, device: torch.device | str = "cpu"
) -> ExplorationEnv:
    return ExplorationEnv(
        cfg.exploration_config(),
        num_envs=cfg.num_envs,
        device=device,
        seed=seed,
        backend=cfg.backend,
    )


def build_critic(cfg: CriticConfig, obs_dim: int, n_actions: int, n_agents: int) -> nn.Module:
    """The critic named by ``critic.name``; every critic has AttentionCritic's signature."""
    if cfg.name == "attention":
        return AttentionCritic(
            obs_dim,
            n_actions,
            n_agents,
            hidden_dim=cfg.hidden_dim,
            n_heads=cfg.n_heads,
            shared_encoders=cfg.shared_encoders,
            grad_scale_shared=cfg.grad_scale_shared,
            attention_logit_reg=cfg.attention_logit_reg,
            precision=cfg.precision,
        )
    raise ValueError(f"critic.name={cfg.name!r}: unknown critic")


def build_learner(
    env: ExplorationEnv,
    policy_cfg: PolicyConfig,
    critic_cfg: CriticConfig,
    algo: AlgorithmConfig,
    device: torch.device | str = "cpu",
) -> Learner:
    config = env.config
    if config.action_type != "discrete":
        raise ValueError(
            f"env action_type={config.action_type!r}: the MAMECS learner takes discrete actions"
        )
    obs_dim, n_actions, n_agents = config.observation_dim, config.n_actions, env.n_agents
    policy_network = make_policy_network(
        obs_dim,
        n_agents,
        n_actions,
        hidden_dim=policy_cfg.hidden_dim,
        share_params=policy_cfg.shared,
    ).to(device)
    critic = build_critic(critic_cfg, obs_dim, n_actions, n_agents).to(device)
    loss = MAMECSLoss(
        policy_network,
        critic,
        gamma=algo.gamma,
        alpha=algo.alpha,
        auto_alpha=algo.auto_alpha,
        reward_scale=algo.reward_scale,
    ).to(device)
    actor = make_actor(policy_network, spec=env.full_action_spec[("agents", "action")])
    return Learner(
        loss=loss,
        actor=actor,
        actor_parameters=list(policy_network.parameters()),
        critic_parameters=list(critic.parameters()),
    )


def learner_from_checkpoint(
    path: str | Path, device: torch.device | str = "cpu"
) -> tuple[Learner, ExplorationConfig]:
    """Rebuilds the networks a checkpoint was trained with and loads their weights."""
    state = load_checkpoint(path, map_location=device)
    saved = state["config"]
    cfg = TrainConfig(
        env=EnvConfig(**saved["env"]),
        algorithm=AlgorithmConfig(**saved["algorithm"]),
        critic=CriticConfig(**saved["critic"]),
        policy=PolicyConfig(**saved["policy"]),
        collector=CollectorConfig(**saved["collector"]),
    )
    env_config = cfg.env.exploration_config()
    env = ExplorationEnv(env_config, num_envs=1, device=device, seed=0)
    learner = build_learner(env, cfg.policy, cfg.critic, cfg.algorithm, device=device)
    learner.loss.load_state_dict(state["loss"])
    return learner, env_config
