"""Policies and critics: the decentralised actors and the centralised attention critic."""

from mamecs.modules.attention_critic import (
    AgentLinear,
    AttentionCritic,
    CriticModule,
    DiscreteActionCritic,
    agent_attention,
    attention_entropy,
)
from mamecs.modules.policies import (
    CategoricalPolicyNetwork,
    make_actor,
    make_policy_network,
)
from mamecs.modules.reference_critic import LoopedAttentionCritic

__all__ = [
    "AgentLinear",
    "AttentionCritic",
    "CategoricalPolicyNetwork",
    "CriticModule",
    "DiscreteActionCritic",
    "LoopedAttentionCritic",
    "agent_attention",
    "attention_entropy",
    "make_actor",
    "make_policy_network",
]
