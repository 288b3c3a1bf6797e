"""bfloat16 mixed precision in the critics: float32 outputs, float32 parameters, values near
float32's, the masking intact, and the same arithmetic in the batched and looped critics."""

import pytest
import torch
import torch.nn.functional as F

from mamecs.configs import CriticConfig
from mamecs.modules import AttentionCritic, LoopedAttentionCritic
from mamecs.modules import precision as mixed

B, N, D, A, HID = 64, 6, 11, 5, 32

pytestmark = pytest.mark.usefixtures("one_thread")


def inputs(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, N, D, generator=gen)
    action = F.one_hot(torch.randint(0, A, (B, N), generator=gen), A).float()
    mask = torch.rand(B, N, generator=gen) < 0.7
    mask[0] = False
    mask[1] = False
    mask[1, 2] = True  # a lone agent
    return obs, action, mask


def pair(**kwargs) -> tuple[AttentionCritic, AttentionCritic]:
    """The same weights in float32 and bfloat16."""
    torch.manual_seed(0)
    exact = AttentionCritic(D, A, N, hidden_dim=HID, n_heads=4, attention_logit_reg=1e-3, **kwargs)
    mixed_net = AttentionCritic(
        D, A, N, hidden_dim=HID, n_heads=4, attention_logit_reg=1e-3, precision="bfloat16", **kwargs
    )
    mixed_net.load_state_dict(exact.state_dict())
    return exact, mixed_net


def relative_error(x: torch.Tensor, reference: torch.Tensor) -> float:
    return float((x - reference).detach().norm() / reference.detach().norm())


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("need_weights", [True, False])
def test_bfloat16_outputs_are_float32_and_near_the_float32_forward(shared, need_weights):
    obs, action, mask = inputs()
    exact, half = pair(shared_encoders=shared)
    q_exact, att_exact = exact(obs, action, mask, need_weights=need_weights)
    q_half, att_half = half(obs, action, mask, need_weights=need_weights)
    assert q_half.dtype == torch.float32
    assert half.last_logit_penalty.dtype == torch.float32
    # bfloat16 keeps 8 significant bits (relative rounding 2^-9 = 0.2%) at every layer.
    assert relative_error(q_half, q_exact) < 2e-2
    assert relative_error(half.last_logit_penalty, exact.last_logit_penalty) < 5e-2
    assert (q_half[~mask] == 0).all()  # inactive slots still give exactly zero
    assert not torch.equal(q_half, q_exact)  # the products did run in bfloat16
    if need_weights:
        assert att_half.dtype == torch.float32
        # Rows of active agents with active others sum to one; the others are zero rows.
        sums = att_half.sum(-1)  # [B, H, N]
        attends = mask & (mask.sum(-1, keepdim=True) > 1)
        rows = attends[:, None].expand_as(sums)
        torch.testing.assert_close(sums[rows], torch.ones(int(rows.sum())))
        assert (sums[~rows] == 0).all()
        assert (att_half - att_exact).abs().max() < 2e-2


def test_bfloat16_gradients_reach_float32_parameters_near_float32_gradients():
    obs, action, mask = inputs(1)
    exact, half = pair()
    weight = torch.randn(B, N, A, generator=torch.Generator().manual_seed(2))
    for net in (exact, half):
        q_all, _ = net(obs, action, mask)
        ((q_all * weight).sum() + net.last_logit_penalty).backward()
    for (name, p_exact), p_half in zip(exact.named_parameters(), half.parameters(), strict=True):
        assert p_half.dtype == torch.float32 and p_half.grad.dtype == torch.float32
        assert torch.isfinite(p_half.grad).all(), name
        # Several bfloat16 layers deep: a few percent, far below a minibatch's own noise.
        assert relative_error(p_half.grad, p_exact.grad) < 0.1, name


def test_bfloat16_batched_and_looped_critics_do_the_same_arithmetic():
    """The benchmark's baseline under bfloat16 computes what the batched critic does, so the
    two are timed on the same work."""
    obs, action, mask = inputs(3)
    _, half = pair()
    looped = LoopedAttentionCritic(
        D, A, N, hidden_dim=HID, n_heads=4, attention_logit_reg=1e-3, precision="bfloat16"
    )
    looped.load_state_dict(half.state_dict())
    q_batched, att_batched = half(obs, action, mask)
    q_looped, att_looped = looped(obs, action, mask)
    assert q_looped.dtype == torch.float32
    # The same bfloat16 roundings, met in another order: a few roundings apart, not more.
    assert relative_error(q_looped, q_batched) < 1e-2
    assert (att_looped - att_batched).abs().max() < 2e-2


def test_a_state_computed_in_bfloat16_serves_the_forward():
    obs, action, mask = inputs(4)
    _, half = pair()
    q_plain, _ = half(obs, action, mask)
    q_shared, _ = half(obs, action, mask, state=half.state_features(obs))
    torch.testing.assert_close(q_shared, q_plain)


def test_auto_means_bfloat16_only_on_a_cpu_with_amx(monkeypatch):
    cpu = torch.device("cpu")
    assert mixed.resolve_precision("float32", cpu) == "float32"
    assert mixed.resolve_precision("bfloat16", cpu) == "bfloat16"
    assert mixed.resolve_precision("auto", torch.device("cuda")) == "float32"
    monkeypatch.setattr(mixed, "cpu_has_amx", lambda: False)
    assert mixed.resolve_precision("auto", cpu) == "float32"
    monkeypatch.setattr(mixed, "cpu_has_amx", lambda: True)
    assert mixed.resolve_precision("auto", cpu) == "bfloat16"


def test_a_float32_critic_leaves_a_callers_autocast_alone_but_keeps_its_q_head_float32():
    obs, action, mask = inputs(5)
    exact, _ = pair()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q_all, _ = exact(obs, action, mask)
    assert q_all.dtype == torch.float32
    assert not torch.equal(q_all, exact(obs, action, mask)[0])  # the caller's bfloat16 ran


@pytest.mark.parametrize("bad", ["fp16", "half", ""])
def test_an_unknown_precision_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="precision"):
        AttentionCritic(D, A, N, precision=bad)
    with pytest.raises(ValueError, match="critic.precision"):
        CriticConfig(precision=bad)
