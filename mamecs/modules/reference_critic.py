"""The attention critic computed the way the original MAAC code does: loops over agents and heads.

``LoopedAttentionCritic`` holds exactly the parameters of a shared-encoder ``AttentionCritic``
(same names and shapes, so either loads the other's ``state_dict``) and evaluates them on
per-agent tensors ``[B, ...]``, one agent and one head at a time, as MAAC's
``utils/critics.py`` does, plus the masking of inactive slots MAAC lacks. It exists as the
reference the batched critic is tested against and as the baseline of
``experiments/bench_train.py``; it is not meant for training.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from mamecs.modules import precision as mixed
from mamecs.modules.attention_critic import AgentLinear, check_heads, scale_grad


class LoopedAttentionCritic(nn.Module):
    """MAAC's per-agent, per-head attention critic; same signature as ``AttentionCritic``.

    Args: as ``AttentionCritic`` with ``shared_encoders=True``. Under ``precision="bfloat16"``
    the layers' products run in bfloat16 and the Q head and the attention weights in float32,
    as there; MAAC sums the weighted values elementwise, which stays float32 here.

    ``forward(obs [B, N, D], action [B, N, |A|], mask [B, N])`` returns
    ``(q_all [B, N, |A|], attention [B, H, N, N])``.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_agents: int,
        hidden_dim: int = 128,
        n_heads: int = 4,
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
        self.grad_scale_shared = grad_scale_shared
        self.attention_logit_reg = attention_logit_reg
        self.sa_encoder = AgentLinear(obs_dim + action_dim, hidden_dim)
        self.state_encoder = AgentLinear(obs_dim, hidden_dim)
        self.query = AgentLinear(hidden_dim, hidden_dim, bias=False)
        self.key = AgentLinear(hidden_dim, hidden_dim, bias=False)
        self.value = AgentLinear(hidden_dim, hidden_dim)
        self.q_fc1 = AgentLinear(2 * hidden_dim, hidden_dim)
        self.q_fc2 = AgentLinear(hidden_dim, action_dim)
        self.last_logit_penalty: torch.Tensor | None = None

    def _head_weights(self, linear: AgentLinear) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """Head h's (W^h, b^h): rows h*d:(h+1)*d of the stacked projection."""
        scale = 1.0 / self.n_agents if self.grad_scale_shared else 1.0
        weight = scale_grad(linear.weight, scale)
        bias = None if linear.bias is None else scale_grad(linear.bias, scale)
        d = self.head_dim
        return [
            (weight[h * d : (h + 1) * d], None if bias is None else bias[h * d : (h + 1) * d])
            for h in range(self.n_heads)
        ]

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        with mixed.autocast(self.precision, obs.device):
            return self._forward(obs, action, mask)

    def _forward(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n, d = self.n_agents, self.head_dim
        mask = mask.to(torch.bool)
        leaky = F.leaky_relu
        scale = 1.0 / n if self.grad_scale_shared else 1.0
        sa_weight = scale_grad(self.sa_encoder.weight, scale)
        sa_bias = scale_grad(self.sa_encoder.bias, scale)
        inputs = [torch.cat([obs[:, i], action[:, i].to(obs.dtype)], -1) for i in range(n)]
        sa_encodings = [leaky(F.linear(x, sa_weight, sa_bias)) for x in inputs]
        s_encodings = [leaky(self.state_encoder(obs[:, i])) for i in range(n)]
        head_keys = [
            [F.linear(e, w) for e in sa_encodings] for w, _ in self._head_weights(self.key)
        ]
        head_values = [
            [leaky(F.linear(e, w, b)) for e in sa_encodings]
            for w, b in self._head_weights(self.value)
        ]
        head_selectors = [
            [F.linear(s, w) for s in s_encodings] for w, _ in self._head_weights(self.query)
        ]

        messages: list[list[torch.Tensor]] = [[] for _ in range(n)]
        attention_rows: list[list[torch.Tensor]] = [[] for _ in range(self.n_heads)]
        penalty = obs.new_zeros(())
        for keys, values, selectors, rows in zip(
            head_keys, head_values, head_selectors, attention_rows, strict=True
        ):
            for i in range(n):
                others = [j for j in range(n) if j != i]
                batch = obs.shape[0]
                if not others:
                    messages[i].append(obs.new_zeros(batch, d))
                    rows.append(obs.new_zeros(batch, n))
                    continue
                k = torch.stack([keys[j] for j in others], 1)  # [B, N-1, d]
                v = torch.stack([values[j] for j in others], 1)
                logits = torch.matmul(selectors[i][:, None, :], k.transpose(1, 2))[:, 0].float()
                valid = mask[:, others] & mask[:, i : i + 1]  # [B, N-1]
                scaled = (logits / math.sqrt(d)).masked_fill(~valid, float("-inf"))
                scaled = torch.where(valid.any(-1, keepdim=True), scaled, 0.0)
                weights = torch.softmax(scaled, -1) * valid
                messages[i].append((weights[..., None] * v).sum(1))
                zero = weights.new_zeros(batch, 1)
                rows.append(torch.cat([weights[:, :i], zero, weights[:, i:]], 1))
                if self.attention_logit_reg:
                    validf = valid.to(logits.dtype)
                    per_b = (logits.square() * validf).sum(-1) / validf.sum(-1).clamp_min(1.0)
                    penalty = penalty + (per_b * mask[:, i]).sum()

        q_all = []
        for i in range(n):
            hidden = leaky(self.q_fc1(torch.cat([s_encodings[i], *messages[i]], -1)))
            with mixed.float32(hidden.device):
                q_all.append(self.q_fc2(hidden.float()) * mask[:, i : i + 1])
        attention = torch.stack([torch.stack(rows, 1) for rows in attention_rows], 1)
        if self.attention_logit_reg:
            active = mask.sum().clamp_min(1).to(obs.dtype)
            self.last_logit_penalty = self.attention_logit_reg * penalty / active
        else:
            self.last_logit_penalty = None
        return torch.stack(q_all, 1), attention
