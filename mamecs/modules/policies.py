"""Decentralised categorical policies over the 5 discrete moves (stay, +x, -x, +y, -y).

Each agent acts on its own observation o_i only (paper §3.1); one network serves every agent
slot by default, since slots are interchangeable, and ``share_params=False`` gives each slot
its own. Inactive slots are masked at the logits: they get the fixed finite logits
``INACTIVE_LOGITS`` = [0, -1e4, ...], under which action 0 has probability 1 to the last bit,
so a sampled or greedy action is 0 and its log-prob and entropy are exactly 0, with no special
case in the distribution and no NaN anywhere.

    policy_network = make_policy_network(obs_dim, n_agents)   # -> ("agents", "logits")
    actor = make_actor(policy_network)                         # -> ("agents", "action"), log-prob
    env.rollout(60, actor)                                     # sampling
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # greedy argmax, for evaluation
        env.rollout(60, actor)
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.distributions import Categorical
from torchrl.data import TensorSpec
from torchrl.modules import MultiAgentMLP, ProbabilisticActor

from mamecs.modules.attention_critic import ACTION_KEY, MASK_KEY, OBSERVATION_KEY

LOGITS_KEY: NestedKey = ("agents", "logits")
ACTION_LOG_PROB_KEY: NestedKey = ("agents", "action_log_prob")
# exp(-1e4) underflows to 0 in every float dtype, and -1e4 fits in float16.
INACTIVE_LOGIT = -1e4


class CategoricalPolicyNetwork(nn.Module):
    """Per-agent MLP from o_i to the logits of pi(.|o_i), masked on inactive slots.

    Args:
        obs_dim: D, one agent's observation width.
        n_agents: N, the number of agent slots.
        n_actions: |A| (5 for the exploration env's discrete moves).
        hidden_dim: width of the two hidden layers (paper: 128).
        depth: number of hidden layers.
        share_params: one network for every slot (default) or one per slot.
        activation_class: hidden activation (LeakyReLU, as MAAC's policies).

    ``forward(observation [B, N, D], mask [B, N]) -> logits [B, N, |A|]``.
    """

    def __init__(
        self,
        obs_dim: int,
        n_agents: int,
        n_actions: int = 5,
        hidden_dim: int = 128,
        depth: int = 2,
        share_params: bool = True,
        activation_class: type[nn.Module] = nn.LeakyReLU,
    ) -> None:
        super().__init__()
        self.obs_dim, self.n_agents, self.n_actions = obs_dim, n_agents, n_actions
        self.mlp = MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=n_actions,
            n_agents=n_agents,
            centralized=False,
            share_params=share_params,
            depth=depth,
            num_cells=hidden_dim,
            activation_class=activation_class,
        )
        inactive = torch.full((n_actions,), INACTIVE_LOGIT)
        inactive[0] = 0.0
        self.register_buffer("inactive_logits", inactive, persistent=False)

    def forward(self, observation: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        logits = self.mlp(observation)
        inactive = self.inactive_logits.to(logits.dtype)
        return torch.where(mask.to(torch.bool)[..., None], logits, inactive)


def make_policy_network(
    obs_dim: int,
    n_agents: int,
    n_actions: int = 5,
    hidden_dim: int = 128,
    depth: int = 2,
    share_params: bool = True,
    activation_class: type[nn.Module] = nn.LeakyReLU,
    observation_key: NestedKey = OBSERVATION_KEY,
    mask_key: NestedKey = MASK_KEY,
    logits_key: NestedKey = LOGITS_KEY,
) -> TensorDictModule:
    """The logits module: ``("agents", "observation")``, ``("agents", "mask")`` -> logits.

    This is what ``MAMECSLoss`` takes as ``actor_network``; see ``CategoricalPolicyNetwork``
    for the arguments.
    """
    network = CategoricalPolicyNetwork(
        obs_dim, n_agents, n_actions, hidden_dim, depth, share_params, activation_class
    )
    return TensorDictModule(network, in_keys=[observation_key, mask_key], out_keys=[logits_key])


def make_actor(
    policy_network: TensorDictModule,
    action_key: NestedKey = ACTION_KEY,
    log_prob_key: NestedKey = ACTION_LOG_PROB_KEY,
    spec: TensorSpec | None = None,
) -> ProbabilisticActor:
    """The acting policy: samples ``("agents", "action")`` int64 [B, N] and its log-prob [B, N].

    Sampling follows the interaction type: random under ``ExplorationType.RANDOM`` (the
    default of rollouts and collectors), the argmax under ``ExplorationType.DETERMINISTIC``.

    Args:
        policy_network: the logits module of ``make_policy_network``.
        action_key, log_prob_key: where the action and its log-prob are written.
        spec: the action spec (for example ``env.full_action_spec[action_key]``), optional.
    """
    logits_key = policy_network.out_keys[0]
    return ProbabilisticActor(
        policy_network,
        in_keys={"logits": logits_key},
        out_keys=[action_key],
        spec=spec,
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=log_prob_key,
    )
