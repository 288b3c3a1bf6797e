"""The MAMECS loss: multi-agent discrete SAC with a shared attention critic (paper §3.3).

One call on a replay batch of transitions ``[B]`` (agent entries ``[B, N, ...]``) returns:

* ``loss_critic``, the joint regression of eq. (4), L_Q = sum_i E[(Q_i(o, a) - y_i)^2], with
  the soft target of eq. (5),
  y_i = s * r_i + gamma * (1 - terminal_i) * E_{a' ~ pi_target(o')}[Q_target_i(o', a')
        - alpha log pi_target(a'_i | o'_i)],
  where the expectation over agent i's own a'_i is exact, sum_a pi(a|o'_i)(q_all'_i[a] -
  alpha log pi(a|o'_i)), and the other agents' a'_\\i are sampled from the target policy (they
  enter Q_target_i only through the attention). Terminal means the agent departed (battery)
  or the episode terminated; truncation by the time limit bootstraps. An agent active at t
  and gone at t' is terminal.
* ``loss_actor``, the policy gradient of eq. (6) with the counterfactual baseline of eq. (7),
  b(o, a_\\i) = sum_a' pi(a'|o_i) Q_i(o, (a', a_\\i)), exact because the critic returns Q_i
  for every action of agent i; all actions a are sampled from the current policy, as MAAC's
  update does, and A_i = Q_i(o, a) - b.
* ``loss_alpha`` when the temperature is learned, and the logged ``entropy`` (nats per
  agent), ``alpha``, ``q_mean`` and, when the critic has attention, ``attention_entropy`` per
  head ``[H]`` (over the agents with an active other), ``attention_entropy_per_agent``
  ``[H, N]`` (per slot; NaN for a slot with no such sample in the batch) and
  ``attention_logit_penalty`` (the critic's logit regulariser, already in ``loss_critic``).

Only agents active at t contribute (agent-samples), and nothing loops over agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from mamecs.modules.attention_critic import (
    CriticModule,
    StateFeatures,
    agent_attention,
    attention_entropies,
)


class MAMECSLoss(LossModule):
    """Multi-agent soft actor-critic with a centralised critic that outputs Q for every action.

    Args:
        actor_network: the policy's logits module (``make_policy_network``), reading
            ``("agents", "observation")``, ``("agents", "mask")`` and writing
            ``("agents", "logits")`` [B, N, |A|]; a ``ProbabilisticActor`` around it works too.
        critic: a module with ``AttentionCritic``'s forward signature, ``(obs, one-hot action,
            mask) -> (q_all [B, N, |A|], attention [B, H, N, N] or None)`` with an
            ``action_dim``, or a ``CriticModule`` around one; the loss keeps the critic's keys
            in step with its own (``set_keys``).
        gamma: discount (paper: 0.99).
        alpha: entropy temperature, or its initial value when learned (paper: 0.2).
        auto_alpha: learn log(alpha) towards ``target_entropy``.
        target_entropy: nats per agent; ``"auto"`` is 0.98 log|A|, TorchRL's discrete default.
        reward_scale: multiplies the rewards in the target (MAAC's reward scaling).
        attention_logit_reg: when given, sets the critic's ``attention_logit_reg`` (MAAC's
            penalty on squared attention logits, added to ``loss_critic``).
        target_actor: keep a target policy (Polyak-averaged by ``SoftUpdate``) for the
            targets, as eq. (5) does; False uses the current policy, detached.
        policy_gradient: ``"sampled"`` (default) is MAAC's estimator,
            log pi(a_i) * (alpha log pi(a_i) - A_i) with a_i sampled; ``"exact"`` sums over
            agent i's actions, sum_a pi(a)(alpha log pi(a) - A_i(a)), which has the same
            expected gradient and less variance.
        agent_reduction: ``"mean"`` (default) averages over the valid agent-samples of the
            batch, so the losses keep their scale whatever the team size; ``"sum"`` is eq. (4)
            to the letter, summed over agents and averaged over the batch.
        n_actions: |A|, when the critic does not tell (``action_dim``).

    Target networks follow TorchRL: ``SoftUpdate(loss, tau=0.005).step()`` after each update.
    Gradient-norm clipping belongs to the trainer's optimiser step.
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys the loss reads and writes; change them with ``set_keys``.

        Attributes:
            observation: o_i, ``[B, N, D]``.
            action: a_i, int64 ``[B, N]``.
            mask: active slots, bool ``[B, N]`` (at t, and under "next" at t').
            reward: r_i, ``[B, N, 1]``, under "next".
            departed: the agent's battery ran out at this step, ``[B, N, 1]``, under "next".
            terminated: per-agent termination flag, ``[B, N, 1]``, under "next".
            logits: the policy's output, ``[B, N, |A|]``.
            state_action_value_all: the critic's q_all, ``[B, N, |A|]``.
            attention: the critic's attention, agent-major ``[B, N, H, N]``.
        """

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        mask: NestedKey = ("agents", "mask")
        reward: NestedKey = ("agents", "reward")
        departed: NestedKey = ("agents", "departed")
        terminated: NestedKey = ("agents", "terminated")
        logits: NestedKey = ("agents", "logits")
        state_action_value_all: NestedKey = ("agents", "state_action_value_all")
        attention: NestedKey = ("agents", "attention")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_critic", "loss_actor", "entropy", "alpha", "q_mean"]

    actor_network: TensorDictModuleBase
    critic_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    critic_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic: nn.Module,
        *,
        gamma: float = 0.99,
        alpha: float = 0.2,
        auto_alpha: bool = False,
        target_entropy: float | Literal["auto"] = "auto",
        reward_scale: float = 1.0,
        attention_logit_reg: float | None = None,
        target_actor: bool = True,
        policy_gradient: Literal["sampled", "exact"] = "sampled",
        agent_reduction: Literal["mean", "sum"] = "mean",
        n_actions: int | None = None,
    ) -> None:
        if policy_gradient not in ("sampled", "exact"):
            raise ValueError(
                f"policy_gradient must be 'sampled' or 'exact', got {policy_gradient!r}"
            )
        if agent_reduction not in ("mean", "sum"):
            raise ValueError(f"agent_reduction must be 'mean' or 'sum', got {agent_reduction!r}")
        if alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        self._in_keys = None
        super().__init__()
        if not isinstance(critic, TensorDictModuleBase):
            critic = CriticModule(critic)
        raw_critic = critic.critic if isinstance(critic, CriticModule) else critic
        if attention_logit_reg is not None:
            if not hasattr(raw_critic, "attention_logit_reg"):
                raise ValueError(
                    f"attention_logit_reg was given but {type(raw_critic).__name__} has no "
                    "attention_logit_reg to set"
                )
            raw_critic.attention_logit_reg = attention_logit_reg
        self._raw_critic = [raw_critic]  # a list: not registered twice as a submodule
        self.convert_to_functional(
            actor_network, "actor_network", create_target_params=target_actor
        )
        self.convert_to_functional(critic, "critic_network", create_target_params=True)
        self._sync_critic_keys()

        self.gamma, self.reward_scale = gamma, reward_scale
        self.policy_gradient, self.agent_reduction = policy_gradient, agent_reduction
        self.auto_alpha = auto_alpha
        log_alpha = torch.tensor(math.log(alpha))
        if auto_alpha:
            self.log_alpha = nn.Parameter(log_alpha)
        else:
            self.register_buffer("log_alpha", log_alpha)
        if target_entropy == "auto":
            n_actions = n_actions or getattr(raw_critic, "action_dim", None)
            if auto_alpha and n_actions is None:
                raise ValueError("target_entropy='auto' needs n_actions (the critic has none)")
            target_entropy = 0.98 * math.log(n_actions) if n_actions else 0.0
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))

    # ------------------------------------------------------------------ keys
    def _sync_critic_keys(self) -> None:
        if isinstance(self.critic_network, CriticModule):
            keys = self.tensor_keys
            self.critic_network.set_keys(
                keys.observation,
                keys.action,
                keys.mask,
                keys.state_action_value_all,
                keys.attention,
            )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._sync_critic_keys()
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        inputs = {*self.actor_network.in_keys, *self.critic_network.in_keys, keys.mask}
        self._in_keys = sorted(
            {
                *inputs,
                *[("next", *_as_tuple(key)) for key in inputs if key != keys.action],
                ("next", *_as_tuple(keys.reward)),
                ("next", *_as_tuple(keys.departed)),
                ("next", *_as_tuple(keys.terminated)),
            },
            key=str,
        )

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def _alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    # ------------------------------------------------------------------ networks
    def _logits(self, tensordict: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        """The policy's logits [B, N, |A|] on a copy of ``tensordict``."""
        with params.to_module(self.actor_network):
            if isinstance(self.actor_network, ProbabilisticTensorDictSequential):
                out = self.actor_network.get_dist_params(tensordict)
            else:
                out = self.actor_network(tensordict)
        return out.get(self.tensor_keys.logits)

    def _critic(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        need_weights: bool = True,
        state: StateFeatures | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(q_all [B, N, |A|], attention [B, H, N, N] or None, logit penalty or None).

        ``need_weights`` and ``state`` are ``AttentionCritic``'s cost hints (dropped for a
        critic without them): the weights are only logged, and ``state`` is
        ``_state_features`` of the same observations under the same ``params``.
        """
        options = {"need_weights": need_weights, "state": state}
        if not isinstance(self.critic_network, CriticModule):  # other modules take no options
            options = {}
        with params.to_module(self.critic_network):
            out = self.critic_network(tensordict, **options)
        attention = out.get(self.tensor_keys.attention, None)
        if attention is not None:
            attention = agent_attention(attention)
        penalty = getattr(self._raw_critic[0], "last_logit_penalty", None)
        return out.get(self.tensor_keys.state_action_value_all), attention, penalty

    def _state_features(self, tensordict: TensorDictBase) -> StateFeatures | None:
        """The current critic's action-free features at o, or None if it has none.

        Both the critic regression (at the stored actions) and the policy baseline (at
        sampled ones) evaluate the current critic at o: this part is computed once for both.
        """
        raw_critic = self._raw_critic[0]
        takes_state = isinstance(self.critic_network, CriticModule) and (
            "state" in self.critic_network.module.options
        )
        if not (takes_state and hasattr(raw_critic, "state_features")):
            return None
        with self.critic_network_params.to_module(self.critic_network):
            return raw_critic.state_features(tensordict.get(self.tensor_keys.observation))

    def _inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow selection of what the networks read, safe to write into."""
        keys = {*self.actor_network.in_keys, *self.critic_network.in_keys}
        return tensordict.select(*keys, strict=False)

    def _agent_mean(self, value: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Reduces [B, N] over the valid agent-samples (see ``agent_reduction``)."""
        total = torch.where(valid, value, torch.zeros_like(value)).sum()
        if self.agent_reduction == "sum":
            return total / max(valid.shape[:-1].numel(), 1)
        return total / valid.sum().clamp_min(1)

    # ------------------------------------------------------------------ losses
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The loss terms of one transition batch; see the module docstring."""
        state = self._state_features(tensordict)
        loss_critic, critic_info = self.critic_loss(tensordict, state)
        loss_actor, actor_info = self.actor_loss(tensordict, state)
        out = {"loss_critic": loss_critic, "loss_actor": loss_actor, **critic_info}
        if self.auto_alpha:
            out["loss_alpha"] = self.alpha_loss(actor_info["agent_entropy"], actor_info["valid"])
        valid = actor_info["valid"]
        out["entropy"] = _valid_mean(actor_info["agent_entropy"], valid)
        out["alpha"] = self._alpha
        return TensorDict(out, batch_size=[])

    def critic_loss(
        self, tensordict: TensorDictBase, state: StateFeatures | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Eq. (4)-(5): the joint soft-Q regression over the agents active at t.

        ``state``: ``_state_features(tensordict)``, when the caller shares it.
        """
        keys = self.tensor_keys
        action, valid = tensordict.get(keys.action), tensordict.get(keys.mask).to(torch.bool)
        q_all, attention, penalty = self._critic(
            self._inputs(tensordict), self.critic_network_params, state=state
        )
        q = q_all.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)  # Q_i(o, a), [B, N]
        target = self.target_value(tensordict).to(q.dtype)
        loss = self._agent_mean((q - target).square(), valid)
        info = {"q_mean": _valid_mean(q.detach(), valid)}
        if penalty is not None:
            # The critic's penalty is per active agent-sample; "sum" counts every agent.
            if self.agent_reduction == "sum":
                penalty = penalty * valid.sum() / max(valid.shape[:-1].numel(), 1)
            loss = loss + penalty
            info["attention_logit_penalty"] = penalty.detach()
        if attention is not None:
            flat = attention.detach().flatten(0, -4)  # [B, H, N, N] over any batch dims
            flat_valid = valid.flatten(0, -2)
            per_head, per_agent = attention_entropies(flat, flat_valid)
            info["attention_entropy"], info["attention_entropy_per_agent"] = per_head, per_agent
        return loss, info

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """y_i of eq. (5), [B, N]: no bootstrap for terminal agents nor those absent at t'."""
        keys = self.tensor_keys
        next_td = tensordict.get("next")
        inputs = self._inputs(next_td)
        logits = self._logits(inputs.copy(), self.target_actor_network_params)
        log_p = F.log_softmax(logits, -1)
        next_action = sample_categorical(log_p.exp())
        inputs.set(keys.action, next_action)
        q_all, _, _ = self._critic(inputs, self.target_critic_network_params, need_weights=False)
        soft_value = (log_p.exp() * (q_all - self._alpha * log_p)).sum(-1)  # [B, N]
        terminal = next_td.get(keys.departed) | next_td.get(keys.terminated)
        continues = next_td.get(keys.mask).to(torch.bool) & ~terminal.squeeze(-1).to(torch.bool)
        reward = next_td.get(keys.reward).squeeze(-1)
        bootstrap = torch.where(continues, soft_value, torch.zeros_like(soft_value))
        return self.reward_scale * reward + self.gamma * bootstrap

    def actor_loss(
        self, tensordict: TensorDictBase, state: StateFeatures | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Eq. (6)-(7): the soft policy gradient with the exact counterfactual baseline.

        Returns the loss and a dict with, per agent-sample [B, N], the policy's ``agent_entropy``,
        the ``valid`` mask, the sampled ``action`` and its ``advantage`` A_i. ``state`` as in
        ``critic_loss``.
        """
        keys = self.tensor_keys
        valid = tensordict.get(keys.mask).to(torch.bool)
        inputs = self._inputs(tensordict)
        logits = self._logits(inputs.copy(), self.actor_network_params)
        log_p = F.log_softmax(logits, -1)  # [B, N, |A|]
        p = log_p.exp()
        with torch.no_grad():
            action = sample_categorical(p.detach())
            inputs.set(keys.action, action)
            q_all, _, _ = self._critic(
                inputs, self.critic_network_params, need_weights=False, state=state
            )
            baseline = (p.detach() * q_all).sum(-1, keepdim=True)  # b(o, a_\i), eq. (7)
            advantage_all = q_all - baseline  # A_i for each own action, others fixed
        alpha = self._alpha
        index = action.unsqueeze(-1)
        advantage = advantage_all.gather(-1, index).squeeze(-1)  # A_i = Q_i(o, a) - b
        if self.policy_gradient == "sampled":
            log_p_a = log_p.gather(-1, index).squeeze(-1)
            per_agent = log_p_a * (alpha * log_p_a - advantage).detach()
        else:
            per_agent = (p * (alpha * log_p - advantage_all).detach()).sum(-1)
        entropy = -(p * log_p).sum(-1)
        info = {
            "agent_entropy": entropy.detach(),
            "valid": valid,
            "action": action,
            "advantage": advantage,
        }
        return self._agent_mean(per_agent, valid), info

    def alpha_loss(self, entropy: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """SAC's temperature loss: log(alpha) * (H - target), per valid agent-sample."""
        gap = (entropy - self.target_entropy).detach()
        return self.log_alpha * _valid_mean(gap, valid)


def sample_categorical(probs: torch.Tensor) -> torch.Tensor:
    """One draw per row of ``probs`` [..., K] (rows summing to 1), int64 [...].

    By the inverse CDF from one uniform per row: the number of cumulative probabilities
    below it. The same law as ``torch.distributions.Categorical(probs).sample()`` at a
    fraction of its cost (no multinomial sampler, no argument checks); a uniform above a
    cumulative sum rounded below 1 takes the last action.
    """
    uniform = torch.rand(probs.shape[:-1] + (1,), dtype=probs.dtype, device=probs.device)
    below = probs.cumsum(-1) < uniform
    return below.sum(-1).clamp_max_(probs.shape[-1] - 1)


def _valid_mean(value: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The mean of [B, N] over the valid agent-samples, for logging and the temperature."""
    return torch.where(valid, value, torch.zeros_like(value)).sum() / valid.sum().clamp_min(1)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
