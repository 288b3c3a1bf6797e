"""The batched attention critic: shapes, the looped MAAC reference, masking and stabilisers."""

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from mamecs.modules import (
    AttentionCritic,
    CriticModule,
    LoopedAttentionCritic,
    agent_attention,
    attention_entropy,
)

B, N, D, A = 6, 5, 7, 5


pytestmark = pytest.mark.usefixtures("one_thread")


def inputs(seed: int = 0, p_active: float = 0.6, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, N, D, generator=gen, dtype=dtype)
    action = torch.randint(0, A, (B, N), generator=gen)
    mask = torch.rand(B, N, generator=gen) < p_active
    mask[0] = True  # everyone
    mask[1] = False  # nobody
    mask[2] = False
    mask[2, 3] = True  # a lone agent
    return obs, F.one_hot(action, A).to(dtype), mask


def critic(**kwargs) -> AttentionCritic:
    torch.manual_seed(0)
    return AttentionCritic(D, A, N, **{"hidden_dim": 16, "n_heads": 4, **kwargs})


@pytest.mark.parametrize("shared", [True, False])
def test_shapes(shared):
    obs, action, mask = inputs()
    q_all, attention = critic(shared_encoders=shared)(obs, action, mask)
    assert q_all.shape == (B, N, A)
    assert attention.shape == (B, 4, N, N)
    assert torch.isfinite(q_all).all() and torch.isfinite(attention).all()
    assert (q_all[~mask] == 0).all()


def test_per_agent_encoders_hold_one_weight_per_slot():
    net = critic(shared_encoders=False)
    assert net.sa_encoder.weight.shape == (N, 16, D + A)
    assert net.q_fc2.weight.shape == (N, A, 16)
    assert net.query.weight.shape == (16, 16)  # the attention stays shared, as in MAAC
    # Same inputs in two slots give different Q: the slots have their own weights.
    obs, action = torch.randn(1, 1, D).expand(1, N, D), F.one_hot(torch.zeros(1, N).long(), A)
    q_all, _ = net(obs, action.float(), torch.ones(1, N, dtype=torch.bool))
    assert not torch.allclose(q_all[0, 0], q_all[0, 1])


@pytest.mark.parametrize("seed", range(4))
def test_batched_equals_looped_reference(seed):
    obs, action, mask = inputs(seed, p_active=0.5 + 0.1 * seed)
    batched = critic(attention_logit_reg=1e-3)
    looped = LoopedAttentionCritic(D, A, N, hidden_dim=16, n_heads=4, attention_logit_reg=1e-3)
    looped.load_state_dict(batched.state_dict())
    q1, att1 = batched(obs, action, mask)
    q2, att2 = looped(obs, action, mask)
    torch.testing.assert_close(q1, q2, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(att1, att2, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(batched.last_logit_penalty, looped.last_logit_penalty)
    # Gradients agree too, the 1/N scaling of the shared modules included.
    (q1.square().sum() + batched.last_logit_penalty).backward()
    (q2.square().sum() + looped.last_logit_penalty).backward()
    for (name, p1), p2 in zip(batched.named_parameters(), looped.parameters(), strict=True):
        torch.testing.assert_close(p1.grad, p2.grad, rtol=1e-4, atol=1e-6, msg=name)


@pytest.mark.parametrize("shared", [True, False])
def test_fused_attention_and_shared_state_change_the_cost_not_the_values(shared):
    """need_weights=False (fused attention) and a reused state give the same Q, penalty and
    gradients as the plain forward, lone and absent agents included."""
    obs, action, mask = inputs(3)
    net = critic(shared_encoders=shared, attention_logit_reg=1e-3)
    weight = torch.randn(B, N, A)

    def run(**options):
        net.zero_grad(set_to_none=True)
        q_all, attention = net(obs, action, mask, **options)
        ((q_all * weight).sum() + net.last_logit_penalty).backward()
        grads = {name: p.grad.clone() for name, p in net.named_parameters()}
        return q_all.detach(), attention, net.last_logit_penalty.detach(), grads

    q_all, attention, penalty, grads = run()
    for options in ({"need_weights": False}, {"need_weights": False, "state": "shared"}):
        if "state" in options:
            options["state"] = net.state_features(obs)
        q_fused, no_attention, penalty_fused, grads_fused = run(**options)
        assert no_attention is None and torch.isfinite(q_fused).all()
        torch.testing.assert_close(q_fused, q_all, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(penalty_fused, penalty)
        for name, grad in grads.items():
            torch.testing.assert_close(grads_fused[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    assert attention is not None
    assert (q_all[1] == 0).all()  # nobody active


def test_a_shared_state_is_left_intact_for_the_next_joint_action():
    """One state serves several joint actions (the loss's regression and baseline), with or
    without gradients: the forward never writes into it, and each gives the Q of a forward
    from scratch."""
    obs, action, mask = inputs(5)
    other = action.roll(1, dims=-1)  # another one-hot joint action
    net = critic()
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            state = net.state_features(obs)
            before = [t.detach().clone() for t in state]
            for joint in (action, other, action):
                q_shared, _ = net(obs, joint, mask, state=state)
                q_alone, _ = net(obs, joint, mask)
                torch.testing.assert_close(q_shared, q_alone, rtol=0, atol=0)
            for kept, was in zip(state, before, strict=True):
                assert torch.equal(kept.detach(), was)


def test_logit_penalty_is_skipped_only_without_weights_and_without_gradients():
    obs, action, mask = inputs(4)
    net = critic(attention_logit_reg=1e-3)
    with torch.no_grad():
        net(obs, action, mask)
        assert net.last_logit_penalty is not None
        net(obs, action, mask, need_weights=False)
        assert net.last_logit_penalty is None


def test_critic_options_are_dropped_for_a_critic_without_them():
    class PlainCritic(torch.nn.Module):
        """A critic with the bare signature: obs, one-hot action, mask."""

        action_dim = A

        def __init__(self) -> None:
            super().__init__()
            self.inner = critic()

        def forward(self, obs, action, mask):
            return self.inner(obs, action, mask)

    plain = PlainCritic()
    module = CriticModule(plain)
    assert module.module.options == frozenset()
    assert CriticModule(plain.inner).module.options == {"need_weights", "state"}
    obs, one_hot, mask = inputs(5)
    td = TensorDict(
        {
            "agents": TensorDict(
                {"observation": obs, "action": one_hot.argmax(-1), "mask": mask}, [B, N]
            )
        },
        [B],
    )
    module(td, need_weights=False)  # a hint: the plain critic computes its weights anyway
    torch.testing.assert_close(td["agents", "state_action_value_all"], plain(obs, one_hot, mask)[0])
    with pytest.raises(TypeError, match="need_weight"):
        module(td, need_weight=False)  # a misspelt option is an error, not a silent no-op
    # Without weights, an attention entry left by an earlier call does not survive.
    fast = CriticModule(plain.inner)
    fast(td)
    assert ("agents", "attention") in td.keys(include_nested=True)
    fast(td, need_weights=False)
    assert ("agents", "attention") not in td.keys(include_nested=True)


def test_attention_is_a_softmax_over_the_other_active_agents():
    obs, action, mask = inputs(1)
    _, attention = critic()(obs, action, mask)
    others = mask[:, None, :] & mask[:, :, None] & ~torch.eye(N, dtype=torch.bool)
    others = others[:, None].expand_as(attention)
    assert (attention[~others] == 0).all()  # self, inactive j, and rows of inactive i
    assert (attention.diagonal(dim1=-2, dim2=-1) == 0).all()
    has_other = others.any(-1)
    torch.testing.assert_close(attention.sum(-1)[has_other], torch.ones(int(has_other.sum())))
    assert (attention[others] > 0).all()


def test_lone_agent_gets_a_zero_message_and_finite_gradients():
    net = critic()
    obs, action, mask = inputs(2)
    obs.requires_grad_(True)
    q_all, attention = net(obs, action, mask)
    assert torch.isfinite(q_all[2, 3]).all() and (attention[2] == 0).all()
    q_all[2, 3].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    assert torch.isfinite(obs.grad).all()
    # Its Q is f(s_i, 0): the message of nobody is zero.
    s = F.leaky_relu(net.state_encoder(obs[2, 3]))
    hidden = F.leaky_relu(net.q_fc1(torch.cat([s, torch.zeros(16)])))
    torch.testing.assert_close(q_all[2, 3], net.q_fc2(hidden))


def test_inactive_agents_do_not_change_active_agents():
    net = critic()
    obs, action, mask = inputs(3)
    q_all, attention = net(obs, action, mask)
    noise = torch.randn_like(obs) * 10 * (~mask)[..., None]
    other_action = F.one_hot(torch.randint(0, A, (B, N)), A).float()
    action2 = torch.where(mask[..., None], action, other_action)
    q2, attention2 = net(obs + noise, action2, mask)
    torch.testing.assert_close(q2, q_all)
    torch.testing.assert_close(attention2, attention)


def test_own_action_enters_only_through_the_gather():
    net = critic()
    obs, action, mask = inputs(4, p_active=1.0)
    mask[:] = True
    q_all, _ = net(obs, action, mask)
    action2 = action.clone()
    action2[:, 0] = action[:, 0].roll(1, -1)  # agent 0 takes another action
    q2, _ = net(obs, action2, mask)
    torch.testing.assert_close(q2[:, 0], q_all[:, 0])  # q_all_0 is independent of a_0
    assert not torch.allclose(q2[:, 1:], q_all[:, 1:])  # the others hear about it


def test_shared_critic_is_permutation_equivariant():
    net = critic()
    obs, action, mask = inputs(5)
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(0))
    q_all, attention = net(obs, action, mask)
    q2, attention2 = net(obs[:, perm], action[:, perm], mask[:, perm])
    torch.testing.assert_close(q2, q_all[:, perm], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(attention2, attention[:, :, perm][..., perm], rtol=1e-5, atol=1e-6)


def test_heads_must_divide_hidden_dim():
    with pytest.raises(ValueError, match="n_heads"):
        AttentionCritic(D, A, N, hidden_dim=30, n_heads=4)


def test_grad_scale_shared_scales_shared_gradients_by_one_over_n():
    obs, action, mask = inputs(6)
    grads = {}
    for scaled in (False, True):
        net = critic(grad_scale_shared=scaled)
        q_all, _ = net(obs, action, mask)
        q_all.square().sum().backward()
        grads[scaled] = {name: p.grad.clone() for name, p in net.named_parameters()}
    shared = {"sa_encoder", "query", "key", "value"}
    for name, grad in grads[True].items():
        expected = grads[False][name] / (N if name.split(".")[0] in shared else 1)
        torch.testing.assert_close(grad, expected, msg=name)


def test_logit_penalty_is_off_by_default_and_differentiable_when_on():
    obs, action, mask = inputs(7)
    net = critic()
    net(obs, action, mask)
    assert net.last_logit_penalty is None
    net = critic(attention_logit_reg=1e-3)
    net(obs, action, mask)
    net.last_logit_penalty.backward()
    assert net.last_logit_penalty > 0 and net.key.weight.grad.abs().sum() > 0


def test_attention_entropy_of_uniform_attention_is_log_k():
    h, n = 3, 6
    mask = torch.zeros(4, n, dtype=torch.bool)
    mask[0, :4] = True  # k = 3 others each
    mask[1, :3] = True  # k = 2
    mask[2, 5] = True  # a lone agent: left out
    allowed = mask[:, None, :] & mask[:, :, None] & ~torch.eye(n, dtype=torch.bool)
    uniform = allowed / allowed.sum(-1, keepdim=True).clamp_min(1)
    attention = uniform[:, None].expand(4, h, n, n)
    per_agent = attention_entropy(attention, mask)
    assert per_agent.shape == (h, n)
    expected = torch.tensor(
        [(math.log(3) + math.log(2)) / 2] * 3 + [math.log(3), math.nan, math.nan]
    )
    torch.testing.assert_close(per_agent, expected.expand(h, n), equal_nan=True)
    pooled = attention_entropy(attention, mask, per_agent=False)
    torch.testing.assert_close(pooled, torch.full((h,), (4 * math.log(3) + 3 * math.log(2)) / 7))


def test_critic_module_reads_integer_actions_from_env_layout():
    net = critic()
    module = CriticModule(net)
    obs, one_hot, mask = inputs(8)
    td = TensorDict(
        {
            "agents": TensorDict(
                {"observation": obs, "action": one_hot.argmax(-1), "mask": mask}, [B, N]
            )
        },
        [B],
    )
    module(td)
    q_all, attention = net(obs, one_hot, mask)
    torch.testing.assert_close(td["agents", "state_action_value_all"], q_all)
    torch.testing.assert_close(agent_attention(td["agents", "attention"]), attention)
    td["agents", "action"] = one_hot  # float actions: not for this critic
    with pytest.raises(NotImplementedError, match="continuous"):
        module(td)
