"""Policies and critics: the decentralised actors and the centralised attention critic."""

from mamecs.modules.attention_critic import (
    AgentLinear,
    AttentionCritic,
    CriticModule,
    DiscreteActionCritic,
    StateFeatures,
    agent_attention,
    attention_entropies,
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
    "StateFeatures",
    "agent_attention",
    "attention_entropies",
    "attention_entropy",
    "make_actor",
    "make_policy_network",
]
