"""The shared multi-head attention critic of MAMECS (paper §3.2-3.3, SPEC §2; MAAC's design).

For every agent slot i of a batch of joint observations and actions, batched over agents and
heads (no Python loop over either):

    e_j = g(o_j, a_j)                                  state-action encoder, keys and values
    s_i = s(o_i)                                       state-only encoder, queries and Q head
    alpha_ij^h = softmax_{j active, j != i}(W_q^h s_i . W_k^h e_j / sqrt(d))        eq. (3)
    x_i = Concat_h sum_j alpha_ij^h LeakyReLU(W_v^h e_j + b_v^h)                     eq. (2)
    q_all_i = f(s_i, x_i) in R^{|A|},   Q_i(o, a) = q_all_i[a_i]                     eq. (1)

Where the paper writes f_i(g_i(o_i, a_i), x_i), the Q head takes the state-only encoding s_i,
as MAAC's code does: q_all_i then holds Q_i(o, (a', a_\\i)) for every action a' of agent i with
the others' actions fixed, which makes the counterfactual baseline
b(o, a_\\i) = sum_a' pi(a'|o_i) Q_i(o, (a', a_\\i)) exact (eq. 7) in one forward pass. Queries
come from s_i for the same reason: agent i's own action reaches Q_i only through the gather.

MAAC's stabilisers, named and switchable here: ``grad_scale_shared`` (the 1/N scaling of the
gradients of the modules every agent's Q flows through) and ``attention_logit_reg`` (the
penalty on squared attention logits, left in ``last_logit_penalty`` for the loss to add;
it is None when there is nothing to differentiate and no weights were asked for).
The other two live elsewhere: gradient-norm clipping in the trainer's optimiser step and
reward normalisation in the loss (``MAMECSLoss(reward_scale=...)``) or the trainer.
"""

from __future__ import annotations

import inspect
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from mamecs.modules import precision as mixed

OBSERVATION_KEY: NestedKey = ("agents", "observation")
ACTION_KEY: NestedKey = ("agents", "action")
MASK_KEY: NestedKey = ("agents", "mask")
STATE_ACTION_VALUE_ALL_KEY: NestedKey = ("agents", "state_action_value_all")
ATTENTION_KEY: NestedKey = ("agents", "attention")
# Keyword options of AttentionCritic.forward that other critics may lack (DiscreteActionCritic).
CRITIC_OPTIONS = ("need_weights", "state")


def scale_grad(tensor: torch.Tensor, scale: float) -> torch.Tensor:
    """``tensor`` unchanged forward; its gradient multiplied by ``scale`` through a hook.

    The hook sits on a view made at each call, not on the parameter itself, so it survives
    deep copies, ``TensorDictParams.to_module`` swaps and state-dict loads.
    """
    if scale == 1.0 or not (torch.is_grad_enabled() and tensor.requires_grad):
        return tensor
    view = tensor.view_as(tensor)
    view.register_hook(lambda grad: grad * scale)
    return view


class AgentLinear(nn.Module):
    """An affine map applied to every agent slot: shared weights, or one set per agent.

    Args:
        in_features: input width.
        out_features: output width.
        n_agents: None shares one ``[out, in]`` weight across slots (the layout of
            ``nn.Linear``); an int stacks one weight per slot, ``[n_agents, out, in]``.
        bias: whether to add a bias.

    Shapes: input ``[..., N, in]``, output ``[..., N, out]``.
    """

    def __init__(
        self, in_features: int, out_features: int, n_agents: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        self.in_features, self.out_features, self.n_agents = in_features, out_features, n_agents
        lead = () if n_agents is None else (n_agents,)
        self.weight = nn.Parameter(torch.empty(*lead, out_features, in_features))
        self.bias = nn.Parameter(torch.empty(*lead, out_features)) if bias else None
        self.grad_scale = 1.0
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's initialisation, drawn for each agent's slice on its own.
        for weight in self.weight.data.view(-1, self.out_features, self.in_features):
            nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
        if self.bias is not None:
            bound = 1.0 / math.sqrt(self.in_features)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(
        self, x: torch.Tensor, columns: slice | None = None, add: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x W^T + b``, or with ``columns`` only those input columns of W (x holds just
        them), so that a layer over concatenated inputs is evaluated part by part: the first
        part carries the bias, and each later part is accumulated onto it (``add``, which
        then takes the place of b), in one ``addmm`` when the weights are shared."""
        weight = scale_grad(self.weight, self.grad_scale)
        if columns is not None:
            weight = weight[..., columns]
        if self.n_agents is None:
            if add is None:
                bias = None if self.bias is None else scale_grad(self.bias, self.grad_scale)
                return F.linear(x, weight, bias)
            flat = torch.addmm(
                add.reshape(-1, self.out_features), x.reshape(-1, x.shape[-1]), weight.t()
            )
            return flat if add.dim() == 2 else flat.view(add.shape)
        out = torch.einsum("...ni,noi->...no", x, weight)
        if add is not None:
            return out + add
        return out if self.bias is None else out + scale_grad(self.bias, self.grad_scale)

    def extra_repr(self) -> str:
        return f"{self.in_features}, {self.out_features}, n_agents={self.n_agents}"


def _leaky_relu(x: torch.Tensor) -> torch.Tensor:
    """LeakyReLU in place, except on a view under autograd: there an in-place op costs a copy
    of the view's base in backward. A shared layer's output on 2-D rows is no view."""
    return F.leaky_relu(x, inplace=not (torch.is_grad_enabled() and x._is_view()))


def check_heads(hidden_dim: int, n_heads: int) -> None:
    """Each head takes an equal part of the encoding: ``n_heads`` must divide ``hidden_dim``."""
    if n_heads < 1 or hidden_dim % n_heads != 0:
        raise ValueError(
            f"n_heads={n_heads} must be >= 1 and divide hidden_dim={hidden_dim}: "
            "each head takes an equal part of the encoding"
        )


def attention_mask(mask: torch.Tensor) -> torch.Tensor:
    """Which j agent i attends to: the *other active* agents, ``[B, N, N]`` bool.

    Rows of inactive agents are all False, so they receive a zero message.
    """
    n = mask.shape[-1]
    not_self = ~torch.eye(n, dtype=torch.bool, device=mask.device)
    return mask[..., :, None] & mask[..., None, :] & not_self


def masked_softmax(logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim restricted to ``allowed``; rows with nothing allowed are 0.

    Filling with the dtype's lowest finite value (not -inf) keeps an empty row finite: it
    softmaxes to a uniform row that the final multiply zeroes, so neither the value nor the
    gradient is ever NaN.
    """
    filled = logits.masked_fill(~allowed, torch.finfo(logits.dtype).min)
    return torch.softmax(filled, dim=-1) * allowed


def fused_attention(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, allowed: torch.Tensor
) -> torch.Tensor:
    """``masked_softmax(q k^T / sqrt(d), allowed) @ v`` without forming the weights.

    Args:
        query, key, value: ``[B, H, N, d]`` (views of ``[B, N, H*d]`` are fine: the fused
            kernel reads strided heads without copying them).
        allowed: ``[B, N, N]`` bool, shared by the heads.

    Returns ``[B, H, N, d]``. Rows with nothing allowed get a zero message, as in
    ``masked_softmax``. No row is masked whole (a kernel may answer NaN for one): such a row
    keeps a zero bias, and its uniform message is replaced by zeros afterwards.
    """
    *batch, h, n, d = query.shape
    query, key, value = (x.reshape(-1, h, n, d) for x in (query, key, value))  # 4-D kernels
    allowed = allowed.reshape(-1, n, n)
    anyone = allowed.any(-1, keepdim=True)  # [B, N, 1]
    bias = torch.zeros(allowed.shape, dtype=query.dtype, device=query.device)
    bias = bias.masked_fill_(anyone & ~allowed, float("-inf")).unsqueeze(-3)
    message = F.scaled_dot_product_attention(query, key, value, attn_mask=bias)
    keep = anyone.unsqueeze(-3).to(message.dtype)  # a product: several times cheaper than where
    message = message * keep if torch.is_grad_enabled() else message.mul_(keep)
    return message.reshape(*batch, h, n, d)


def attention_entropy(
    attention: torch.Tensor, mask: torch.Tensor, per_agent: bool = True
) -> torch.Tensor:
    """Mean entropy (nats) of each agent's attention over the other active agents.

    Args:
        attention: ``[B, H, N, N]``, rows over the attended agents j (zero off the active
            others), as returned by ``AttentionCritic``.
        mask: ``[B, N]`` bool, the active slots.
        per_agent: True gives ``[H, N]``, the mean over the batch entries where slot i is
            active with at least one active other (NaN for a slot that never is); False gives
            ``[H]``, the mean over all such agent-samples.

    Agents without an active other are left out: they attend to nobody, so their attention
    has no distribution. Uniform attention over k others has entropy log k.
    """
    per_head, per_slot = attention_entropies(attention, mask)
    return per_slot if per_agent else per_head


def attention_entropies(
    attention: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Both reductions of ``attention_entropy`` from one pass: ``([H], [H, N])``."""
    # 0 log 0 = 0 as 0 * log(tiny): the same values as xlogy at under half its cost here.
    log_attention = attention.clamp_min(torch.finfo(attention.dtype).tiny).log()
    entropy = -(attention * log_attention).sum(-1)  # [B, H, N]
    mask = mask.to(torch.bool)
    # Agent i attends to someone when it and at least one other agent are active.
    counted = (mask & (mask.sum(-1, keepdim=True) > 1)).to(entropy.dtype)[:, None, :]  # [B, 1, N]
    total = (entropy * counted).sum(0)  # [H, N]
    count = counted.sum(0)  # [1, N]
    # 0 / 0 = NaN marks a slot with no sample.
    return total.sum(-1) / count.sum().clamp_min(1.0), total / count


class StateFeatures(NamedTuple):
    """What ``AttentionCritic`` computes from the observations alone: ``[B * N, hid]`` each
    with shared encoders, ``[B, N, hid]`` with per-slot ones."""

    sa_obs: torch.Tensor  # the observation columns of g's pre-activation, with its bias
    query: torch.Tensor  # W_q s_i, all heads
    head_state: torch.Tensor  # the s_i columns of f's first layer, with its bias


class AttentionCritic(nn.Module):
    """The MAMECS/MAAC multi-head attention critic, batched over agents and heads.

    Args:
        obs_dim: D, the width of one agent's observation.
        action_dim: |A|, the number of discrete actions (actions come in one-hot).
        n_agents: N, the number of agent slots.
        hidden_dim: width of the encodings and of the Q head (paper: 128).
        n_heads: H, attention heads (paper: 4); each has width ``hidden_dim // n_heads``.
        shared_encoders: True shares the encoders g, s and the Q head f across slots (the
            agents are interchangeable slots); False gives each slot its own. The attention
            projections W_q, W_k, W_v are always shared, as in MAAC.
        grad_scale_shared: scale by 1/N the gradients of the state-action encoder and the
            attention projections, which every agent's Q_i flows through (MAAC's
            ``scale_shared_grads``); N is the number of slots.
        attention_logit_reg: coefficient of MAAC's penalty on the squared (unscaled)
            attention logits; 0 disables it. MAAC uses 1e-3.
        precision: ``"float32"``, ``"bfloat16"`` (mixed precision: the layers' products in
            bfloat16, the Q head, the attention weights and the penalty in float32) or
            ``"auto"`` (bfloat16 on a CPU with AMX, else float32); see
            ``mamecs.modules.precision``. The outputs are float32 either way.

    ``forward(obs [B, N, D], action [B, N, |A|], mask [B, N])`` returns
    ``(q_all [B, N, |A|], attention [B, H, N, N])``. Inactive slots get ``q_all = 0`` and
    zero attention rows; an active agent with no active other gets a zero message x_i.
    ``need_weights=False`` skips the weights (fused attention) and ``state=`` reuses
    ``state_features(obs)``; neither changes q_all.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_agents: int,
        hidden_dim: int = 128,
        n_heads: int = 4,
        shared_encoders: bool = True,
        grad_scale_shared: bool = True,
        attention_logit_reg: float = 0.0,
        precision: str = "float32",
    ) -> None:
        super().__init__()
        check_heads(hidden_dim, n_heads)
        self.obs_dim, self.action_dim, self.n_agents = obs_dim, action_dim, n_agents
        self.hidden_dim, self.n_heads = hidden_dim, n_heads
        self.head_dim = hidden_dim // n_heads
        self.precision = mixed.check_precision(precision)
        self.shared_encoders = shared_encoders
        self.attention_logit_reg = attention_logit_reg
        per_agent = None if shared_encoders else n_agents
        self.sa_encoder = AgentLinear(obs_dim + action_dim, hidden_dim, per_agent)  # g
        self.state_encoder = AgentLinear(obs_dim, hidden_dim, per_agent)  # s
        # The H heads' W^h stacked along the output dim: rows h*d:(h+1)*d are head h.
        self.query = AgentLinear(hidden_dim, hidden_dim, bias=False)
        self.key = AgentLinear(hidden_dim, hidden_dim, bias=False)
        self.value = AgentLinear(hidden_dim, hidden_dim)
        self.q_fc1 = AgentLinear(2 * hidden_dim, hidden_dim, per_agent)  # f, two layers
        self.q_fc2 = AgentLinear(hidden_dim, action_dim, per_agent)
        self.grad_scale_shared = grad_scale_shared
        self.last_logit_penalty: torch.Tensor | None = None

    @property
    def shared_modules(self) -> tuple[AgentLinear, ...]:
        """The modules every agent's Q_i flows through (MAAC's ``shared_modules``)."""
        return (self.sa_encoder, self.query, self.key, self.value)

    @property
    def grad_scale_shared(self) -> bool:
        return self._grad_scale_shared

    @grad_scale_shared.setter
    def grad_scale_shared(self, value: bool) -> None:
        self._grad_scale_shared = bool(value)
        for module in self.shared_modules:
            module.grad_scale = 1.0 / self.n_agents if value else 1.0

    def state_features(self, obs: torch.Tensor) -> StateFeatures:
        """The part of the forward pass that the actions do not touch (``StateFeatures``).

        ``forward(obs, action, mask, state=critic.state_features(obs))`` equals
        ``forward(obs, action, mask)``; computing the features once serves several joint
        actions at the same observations and parameters (the loss's critic regression at
        the stored actions and its policy baseline at sampled ones).
        """
        hid = self.hidden_dim
        with mixed.autocast(self.precision, obs.device):
            obs = self._rows(obs)
            s = _leaky_relu(self.state_encoder(obs))
            return StateFeatures(
                sa_obs=self.sa_encoder(obs, columns=slice(0, self.obs_dim)),
                query=self.query(s),
                head_state=self.q_fc1(s, columns=slice(0, hid)),
            )

    def _rows(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` [..., N, F] as the rows [B * N, F] that shared layers take (per-slot layers
        keep the slot dim): their outputs are then fresh tensors, which the activations can
        overwrite in place even under autograd."""
        return x.reshape(-1, x.shape[-1]) if self.shared_encoders else x

    def forward(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        mask: torch.Tensor,
        need_weights: bool = True,
        state: StateFeatures | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Q for every action of every agent, and the attention weights.

        Args:
            obs: ``[B, N, D]`` observations.
            action: ``[B, N, |A|]`` one-hot actions (float).
            mask: ``[B, N]`` bool, active slots.
            need_weights: return the attention weights. False computes the messages with
                fused scaled-dot-product attention instead, which never forms the weights
                (faster, same values), and returns None in their place.
            state: ``state_features(obs)``, when already computed for these observations
                with these parameters.

        Returns:
            q_all ``[B, N, |A|]`` and attention ``[B, H, N, N]`` (row i: alpha_i.^h) or None.
        """
        with mixed.autocast(self.precision, obs.device):
            return self._forward(obs, action, mask.to(torch.bool), need_weights, state)

    def _forward(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        mask: torch.Tensor,
        need_weights: bool,
        state: StateFeatures | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        *batch, n, _ = obs.shape
        h, d, hid = self.n_heads, self.head_dim, self.hidden_dim
        if state is None:
            state = self.state_features(obs)
        action = self._rows(action.to(obs.dtype))
        # g(o_j, a_j) over the concatenation [o_j, a_j], as the sum of its two column blocks.
        e = self.sa_encoder(action, columns=slice(self.obs_dim, None), add=state.sa_obs)
        e = _leaky_relu(e)  # [B * N, hid], or [B, N, hid] with per-slot encoders

        def heads(x: torch.Tensor) -> torch.Tensor:  # -> [B, H, N, d], a view
            return x.reshape(*batch, n, h, d).transpose(-3, -2)

        query, key = heads(state.query), heads(self.key(e))
        value = heads(_leaky_relu(self.value(e)))
        allowed = attention_mask(mask)  # [B, N, N]
        penalised = bool(self.attention_logit_reg) and (need_weights or torch.is_grad_enabled())
        # float32 (a no-op unless the products ran in bfloat16): the weights and the penalty
        # are outputs.
        logits = (query @ key.transpose(-1, -2)).float() if need_weights or penalised else None
        attention = None
        if need_weights:
            # Scaled dot product, as MAAC and "Attention is all you need" do (eq. 3 is unscaled).
            attention = masked_softmax(logits / math.sqrt(d), allowed.unsqueeze(-3))
            message = attention @ value
        else:
            message = fused_attention(query, key, value, allowed)
        message = message.transpose(-3, -2).reshape(e.shape)  # x_i
        hidden = self.q_fc1(message, columns=slice(hid, None), add=state.head_state)
        hidden = _leaky_relu(hidden)
        with mixed.float32(hidden.device):
            q_all = self.q_fc2(hidden.float()).view(*batch, n, self.action_dim) * mask[..., None]
        self.last_logit_penalty = (
            self._logit_penalty(logits, allowed.unsqueeze(-3), mask) if penalised else None
        )
        return q_all, attention

    def _logit_penalty(
        self, logits: torch.Tensor, allowed: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """MAAC's regulariser: coef * sum_h mean_{active i} mean_{j} (logit_ij^h)^2.

        The two means are one weight per (i, j) pair, shared by the heads: 1 / (number of
        j allowed for i) / (number of active i), and zero where j is not allowed.
        """
        allowed = allowed.to(logits.dtype)  # [B, 1, N, N]; rows of inactive i are empty
        per_row = allowed.sum(-1, keepdim=True).clamp_min(1.0)
        n_active = mask.sum().clamp_min(1).to(logits.dtype)
        weight = allowed / (per_row * n_active)
        return self.attention_logit_reg * (logits.square() * weight).sum()


class DiscreteActionCritic(nn.Module):
    """Adapts a one-hot critic to the tensordict layout: integer actions in, agent-major out.

    Args:
        critic: a module with ``AttentionCritic``'s forward signature and an ``action_dim``.

    ``forward(obs [B, N, D], action int [B, N], mask [B, N], **options)`` returns
    ``(q_all [B, N, |A|], attention [B, N, H, N] or None)``: the attention is transposed so
    that agent i's rows over all heads sit at index i of the agent dim, which lets it live
    under ``"agents"`` next to the other per-agent entries (``agent_attention`` undoes it). A
    critic without attention may return ``(q_all, None)``. The ``options`` of
    ``AttentionCritic.forward`` (``need_weights``, ``state``) are hints that change the cost,
    not the values: they reach the critic when its forward takes them and are dropped when
    it does not.
    """

    def __init__(self, critic: nn.Module) -> None:
        super().__init__()
        self.critic = critic
        self.action_dim = int(critic.action_dim)
        parameters = inspect.signature(critic.forward).parameters
        self.options = frozenset(name for name in CRITIC_OPTIONS if name in parameters)

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor, **options
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if action.dtype.is_floating_point or action.shape != obs.shape[:-1]:
            raise NotImplementedError(
                f"the discrete critic takes integer actions of shape {tuple(obs.shape[:-1])} "
                f"in [0, {self.action_dim}), got {action.dtype} {tuple(action.shape)}: "
                "continuous actions are not supported by this critic"
            )
        one_hot = F.one_hot(action.long(), self.action_dim).to(obs.dtype)
        unknown = set(options) - set(CRITIC_OPTIONS)
        if unknown:
            raise TypeError(
                f"unknown critic options {sorted(unknown)}: the options are {CRITIC_OPTIONS}"
            )
        taken = {name: value for name, value in options.items() if name in self.options}
        q_all, attention = self.critic(obs, one_hot, mask, **taken)
        return q_all, None if attention is None else agent_attention(attention)


def agent_attention(attention: torch.Tensor) -> torch.Tensor:
    """Swaps the head and agent dims: ``[B, H, N, N]`` <-> ``[B, N, H, N]``."""
    return attention.transpose(-3, -2)


class CriticModule(TensorDictModuleBase):
    """A discrete-action critic as a tensordict module, the form ``MAMECSLoss`` calls.

    Reads ``("agents", "observation")`` [B, N, D], ``("agents", "action")`` int [B, N] and
    ``("agents", "mask")`` [B, N]; writes ``("agents", "state_action_value_all")``
    [B, N, |A|] and, when the critic has attention, ``("agents", "attention")`` [B, N, H, N]
    (agent-major, so it fits the ``[B, N]`` batch of ``"agents"``; ``agent_attention`` turns
    it back to [B, H, N, N]).

    Args:
        critic: any module with ``AttentionCritic``'s forward signature (one-hot actions in,
            ``(q_all, attention or None)`` out) and an ``action_dim`` attribute.
        observation_key, action_key, mask_key: where the inputs are read.
        value_key, attention_key: where the outputs are written.
    """

    def __init__(
        self,
        critic: nn.Module,
        observation_key: NestedKey = OBSERVATION_KEY,
        action_key: NestedKey = ACTION_KEY,
        mask_key: NestedKey = MASK_KEY,
        value_key: NestedKey = STATE_ACTION_VALUE_ALL_KEY,
        attention_key: NestedKey = ATTENTION_KEY,
    ) -> None:
        super().__init__()
        self.module = DiscreteActionCritic(critic)
        self.set_keys(observation_key, action_key, mask_key, value_key, attention_key)

    def set_keys(
        self,
        observation_key: NestedKey,
        action_key: NestedKey,
        mask_key: NestedKey,
        value_key: NestedKey,
        attention_key: NestedKey,
    ) -> None:
        """Where the inputs are read and the outputs written."""
        self.in_keys = [observation_key, action_key, mask_key]
        self.out_keys = [value_key, attention_key]

    @property
    def critic(self) -> nn.Module:
        """The wrapped critic (one-hot actions)."""
        return self.module.critic

    def forward(self, tensordict: TensorDictBase, **options) -> TensorDictBase:
        """Writes q_all and the attention; ``options`` as in ``DiscreteActionCritic``. When
        no attention was computed, an attention entry left from an earlier call is removed,
        so that what the tensordict holds always belongs to its q_all."""
        q_all, attention = self.module(*(tensordict.get(key) for key in self.in_keys), **options)
        value_key, attention_key = self.out_keys
        tensordict.set(value_key, q_all)
        if attention is not None:
            tensordict.set(attention_key, attention)
        elif attention_key in tensordict.keys(include_nested=True):
            del tensordict[attention_key]
        return tensordict
