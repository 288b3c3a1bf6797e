"""MAMECSLoss: named terms, gradient routing, masking, the exact baseline, targets, learning."""

import copy
import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

from mamecs.losses import MAMECSLoss
from mamecs.losses.mamecs import sample_categorical
from mamecs.modules import AttentionCritic, make_actor, make_policy_network

B, N, D, A, H = 32, 4, 6, 5, 2


pytestmark = pytest.mark.usefixtures("one_thread")


def transition(seed: int = 0, batch: int = B, p_active: float = 0.7) -> TensorDict:
    """A replay batch [B] shaped like ExplorationEnv's: departures, arrivals, inactive slots."""
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, N, generator=gen) < p_active
    departed = mask & (torch.rand(batch, N, generator=gen) < 0.25)
    arrived = ~mask & (torch.rand(batch, N, generator=gen) < 0.3)
    next_mask = (mask & ~departed) | arrived
    action = torch.randint(0, A, (batch, N), generator=gen) * mask
    reward = torch.randn(batch, N, 1, generator=gen) * mask[..., None]
    obs = torch.randn(batch, N, D, generator=gen) * mask[..., None]
    next_obs = torch.randn(batch, N, D, generator=gen) * next_mask[..., None]
    flags = torch.zeros(batch, N, 1, dtype=torch.bool)
    now = {"observation": obs, "action": action, "mask": mask}
    after = {
        "observation": next_obs,
        "mask": next_mask,
        "reward": reward,
        "departed": departed[..., None],
        "terminated": flags,
        "truncated": flags.clone(),
    }
    return TensorDict(
        {
            "agents": TensorDict(now, [batch, N]),
            "next": TensorDict({"agents": TensorDict(after, [batch, N])}, [batch]),
        },
        [batch],
    )


def make_loss(seed: int = 0, **kwargs) -> tuple[MAMECSLoss, SoftUpdate]:
    torch.manual_seed(seed)
    policy = make_policy_network(D, N, hidden_dim=16)
    critic = AttentionCritic(D, A, N, hidden_dim=16, n_heads=H)
    loss = MAMECSLoss(policy, critic, **kwargs)
    return loss, SoftUpdate(loss, tau=0.1)


def run(loss: MAMECSLoss, td: TensorDict, seed: int = 1) -> TensorDict:
    torch.manual_seed(seed)  # the loss samples actions
    return loss(td)


@pytest.mark.parametrize("auto_alpha", [False, True])
def test_loss_terms_are_finite_and_named(auto_alpha):
    loss, _ = make_loss(auto_alpha=auto_alpha, attention_logit_reg=1e-3)
    out = run(loss, transition())
    expected = {"loss_critic", "loss_actor", "entropy", "alpha", "q_mean", "attention_entropy"}
    expected |= {"attention_entropy_per_agent", "attention_logit_penalty"}
    expected |= {"loss_alpha"} if auto_alpha else set()
    assert set(out.keys()) == expected
    assert out["attention_entropy"].shape == (H,)
    assert out["attention_entropy_per_agent"].shape == (H, N)
    assert all(torch.isfinite(value).all() for value in out.values())
    assert out["alpha"] == pytest.approx(0.2)
    assert 0 < out["entropy"] <= math.log(A) + 1e-6


def trainable(params) -> list[torch.Tensor]:
    """The parameters of a network's TensorDictParams, without its buffers."""
    return [p for p in params.values(True, True) if p.requires_grad]


def grads(params) -> list[torch.Tensor | None]:
    return [p.grad for p in trainable(params)]


def test_critic_loss_trains_the_critic_only_and_actor_loss_the_actor_only():
    loss, _ = make_loss(auto_alpha=True)
    out = run(loss, transition())
    out["loss_critic"].backward(retain_graph=True)
    assert all(g is not None and g.abs().sum() > 0 for g in grads(loss.critic_network_params))
    assert all(g is None for g in grads(loss.actor_network_params))
    assert loss.log_alpha.grad is None
    loss.zero_grad(set_to_none=True)
    out["loss_actor"].backward(retain_graph=True)
    assert all(g is not None and g.abs().sum() > 0 for g in grads(loss.actor_network_params))
    assert all(g is None for g in grads(loss.critic_network_params))
    loss.zero_grad(set_to_none=True)
    out["loss_alpha"].backward()
    assert loss.log_alpha.grad is not None
    assert all(g is None for g in grads(loss.actor_network_params))
    target_params = loss.target_critic_network_params.values(True, True)
    assert all(p.grad is None for p in target_params)


def test_shared_critic_state_and_fused_passes_leave_the_losses_unchanged():
    """The loss computes the critic's action-free features once and skips the attention
    weights where it does not log them; a critic without these options gives the same terms."""

    class PlainCritic(torch.nn.Module):
        action_dim = A

        def __init__(self, inner: AttentionCritic) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, obs, action, mask):
            return self.inner(obs, action, mask)

        @property
        def last_logit_penalty(self):
            return self.inner.last_logit_penalty

    class RecordingCritic(AttentionCritic):
        """Notes each state_features call and each forward's options."""

        calls: list = []

        def state_features(self, obs):
            self.calls.append("state_features")
            return super().state_features(obs)

        def forward(self, obs, action, mask, need_weights=True, state=None):
            self.calls.append((need_weights, state is not None))
            return super().forward(obs, action, mask, need_weights, state)

    torch.manual_seed(0)
    policy = make_policy_network(D, N, hidden_dim=16)
    critic = AttentionCritic(D, A, N, hidden_dim=16, n_heads=H, attention_logit_reg=1e-3)
    recording = RecordingCritic(D, A, N, hidden_dim=16, n_heads=H, attention_logit_reg=1e-3)
    recording.load_state_dict(critic.state_dict())
    loss = MAMECSLoss(copy.deepcopy(policy), recording)
    plain = MAMECSLoss(policy, PlainCritic(critic))
    td = transition(4)
    fast, slow = run(loss, td), run(plain, td)
    # Once for both passes at o; the target pass at o' computes its own (target parameters);
    # weights only in the logged regression pass.
    assert recording.calls == [
        "state_features",
        (True, True),  # the regression at (o, a)
        (False, False),  # the target at o'...
        "state_features",  # ...from its own features
        (False, True),  # the baseline at o, sampled actions
    ]
    for key in ("loss_critic", "loss_actor", "entropy", "q_mean", "attention_entropy"):
        torch.testing.assert_close(fast[key], slow[key], msg=key)
    (fast["loss_critic"] + fast["loss_actor"]).backward()
    (slow["loss_critic"] + slow["loss_actor"]).backward()
    for p1, p2 in zip(loss.parameters(), plain.parameters(), strict=True):
        if p1.grad is not None or p2.grad is not None:
            torch.testing.assert_close(p1.grad, p2.grad, rtol=1e-4, atol=1e-6)


def test_inactive_agents_data_do_not_change_the_losses():
    loss, _ = make_loss(attention_logit_reg=1e-3)
    td = transition(2)
    out = run(loss, td)
    gen = torch.Generator().manual_seed(9)
    noisy = td.clone()
    off, next_off = ~td["agents", "mask"], ~td["next", "agents", "mask"]
    noisy["agents", "observation"] += 5 * torch.randn(B, N, D, generator=gen) * off[..., None]
    other_action = torch.randint(0, A, (B, N), generator=gen)
    noisy["agents", "action"] = torch.where(off, other_action, td["agents", "action"])
    noisy["next", "agents", "reward"] += 5 * off[..., None]
    next_noise = 5 * torch.randn(B, N, D, generator=gen) * next_off[..., None]
    noisy["next", "agents", "observation"] += next_noise
    noisy["next", "agents", "departed"] |= off[..., None]
    out2 = run(loss, noisy)
    for key, value in out.items():
        torch.testing.assert_close(out2[key], value, msg=key)


class KnownCritic(nn.Module):
    """Q_i(o, (a', a_\\i)) = o_i[a'] + sum_{active j != i} c[a_j]: known in closed form."""

    action_dim = A

    def __init__(self, others: float = 1.0) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))
        self.others = others

    def forward(self, obs, action, mask):
        c = self.others * torch.arange(A, dtype=obs.dtype)
        per_agent = (action @ c) * mask  # c[a_j], [B, N]
        others = per_agent.sum(-1, keepdim=True) - per_agent
        q_all = self.scale * (obs[..., :A] + others[..., None])
        return q_all * mask[..., None], None


def test_advantage_uses_the_exact_counterfactual_baseline():
    torch.manual_seed(0)
    policy = make_policy_network(D, N, hidden_dim=16)
    loss = MAMECSLoss(policy, KnownCritic())
    td = transition(3)
    _, info = loss.actor_loss(td)
    obs, mask, action = td["agents", "observation"], td["agents", "mask"], info["action"]
    probs = policy(td.clone())["agents", "logits"].softmax(-1)
    c = torch.arange(A, dtype=obs.dtype)
    per_agent = c[action] * mask
    q_all = obs[..., :A] + (per_agent.sum(-1, keepdim=True) - per_agent)[..., None]
    q = q_all.gather(-1, action[..., None]).squeeze(-1)
    expected = q - (probs * q_all).sum(-1)  # A_i = Q_i(o, a) - sum_a' pi(a'|o_i) Q_i(o, (a', a_\i))
    torch.testing.assert_close(info["advantage"][mask], expected[mask])
    # The others' actions shift every Q_i(o, (., a_\i)) alike, so they cancel in A_i.
    own = obs[..., :A].gather(-1, action[..., None]).squeeze(-1) - (probs * obs[..., :A]).sum(-1)
    torch.testing.assert_close(info["advantage"][mask], own[mask])


def test_exact_policy_gradient_matches_the_sampled_one_on_average():
    torch.manual_seed(0)
    policy = make_policy_network(D, N, hidden_dim=8)
    td = transition(4, batch=1).expand(4000).clone()  # one state, many sampled actions
    grads_by_kind = {}
    for kind in ("sampled", "exact"):
        loss = MAMECSLoss(policy, KnownCritic(), policy_gradient=kind, target_actor=False)
        loss.zero_grad(set_to_none=True)
        torch.manual_seed(1)
        loss.actor_loss(td)[0].backward()
        grads_by_kind[kind] = torch.cat([g.flatten() for g in grads(loss.actor_network_params)])
    cosine = F.cosine_similarity(grads_by_kind["sampled"], grads_by_kind["exact"], dim=0)
    assert cosine > 0.95


def test_targets_stop_at_departure_and_termination_and_bootstrap_otherwise():
    torch.manual_seed(0)
    policy = make_policy_network(D, N, hidden_dim=16)
    gamma, alpha, scale = 0.9, 0.3, 2.0
    loss = MAMECSLoss(policy, KnownCritic(others=0.0), gamma=gamma, alpha=alpha, reward_scale=scale)
    SoftUpdate(loss, tau=0.1)
    td = transition(5)
    td["next", "agents", "terminated"][:, 0] = True  # slot 0's episode terminated
    td["next", "agents", "truncated"][:] = True  # time limit: not terminal
    y = loss.target_value(td)
    reward = td["next", "agents", "reward"].squeeze(-1)
    nxt = td["next", "agents"]
    stops = nxt["departed"].squeeze(-1) | nxt["terminated"].squeeze(-1) | ~nxt["mask"]
    torch.testing.assert_close(y[stops], scale * reward[stops])
    log_p = policy(td["next"].clone())["agents", "logits"].log_softmax(-1)
    soft_value = (log_p.exp() * (nxt["observation"][..., :A] - alpha * log_p)).sum(-1)
    expected = scale * reward + gamma * soft_value
    assert (~stops).sum() > 5
    torch.testing.assert_close(y[~stops], expected[~stops])


def test_soft_update_moves_the_target_parameters():
    loss, updater = make_loss()
    before = loss.target_critic_network_params.clone()
    actor_before = loss.target_actor_network_params.clone()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    out = run(loss, transition())
    (out["loss_critic"] + out["loss_actor"]).backward()
    optimizer.step()
    updater.step()
    online = loss.critic_network_params
    for key, target in loss.target_critic_network_params.items(True, True):
        expected = 0.9 * before.get(key) + 0.1 * online.get(key).detach()
        torch.testing.assert_close(target, expected)
        assert not torch.equal(target, before.get(key))
    actor_keys = [key for key, p in loss.actor_network_params.items(True, True) if p.requires_grad]
    targets = loss.target_actor_network_params
    assert all(not torch.equal(targets.get(key), actor_before.get(key)) for key in actor_keys)


def test_set_keys_renames_every_key_once():
    loss, _ = make_loss()
    td = transition(6)
    out = run(loss, td)
    renamed = td.clone()
    renamed.rename_key_(("agents", "action"), ("agents", "move"))
    renamed.rename_key_(("next", "agents", "reward"), ("next", "agents", "gain"))
    loss.set_keys(action=("agents", "move"), reward=("agents", "gain"))
    assert ("agents", "move") in loss.critic_network.in_keys
    assert ("next", "agents", "gain") in loss.in_keys
    out2 = run(loss, renamed)
    for key, value in out.items():
        torch.testing.assert_close(out2[key], value, msg=key)


def test_probabilistic_actor_and_sum_reduction():
    loss, _ = make_loss()
    td = transition(7)
    out = run(loss, td)
    torch.manual_seed(0)
    actor = make_actor(make_policy_network(D, N, hidden_dim=16))
    critic = AttentionCritic(D, A, N, hidden_dim=16, n_heads=H)
    summed = MAMECSLoss(actor, critic, agent_reduction="sum")
    SoftUpdate(summed, tau=0.1)
    out2 = run(summed, td)
    agents_per_sample = td["agents", "mask"].sum() / B
    for key in ("loss_critic", "loss_actor"):
        torch.testing.assert_close(out2[key], out[key] * agents_per_sample, msg=key)
    torch.testing.assert_close(out2["q_mean"], out["q_mean"])


def test_a_few_hundred_updates_learn_the_better_action():
    """A one-step bandit: every agent gets reward 1 for action 2 and 0 otherwise."""
    torch.manual_seed(0)
    n_agents = 3
    policy = make_policy_network(D, n_agents, hidden_dim=32)
    critic = AttentionCritic(D, A, n_agents, hidden_dim=32, n_heads=2)
    loss = MAMECSLoss(policy, critic, alpha=0.05)
    updater = SoftUpdate(loss, tau=0.05)
    critic_opt = torch.optim.Adam(trainable(loss.critic_network_params), lr=3e-3)
    actor_opt = torch.optim.Adam(trainable(loss.actor_network_params), lr=3e-3)

    def batch(size: int) -> TensorDict:
        mask = torch.rand(size, n_agents) < 0.8
        action = torch.randint(0, A, (size, n_agents)) * mask
        reward = ((action == 2) & mask).float()[..., None]
        obs = torch.randn(size, n_agents, D) * mask[..., None]
        after = {
            "observation": torch.zeros(size, n_agents, D),
            "mask": torch.zeros(size, n_agents, dtype=torch.bool),
            "reward": reward,
            "departed": mask[..., None],
            "terminated": torch.zeros(size, n_agents, 1, dtype=torch.bool),
        }
        return TensorDict(
            {
                "agents": TensorDict(
                    {"observation": obs, "action": action, "mask": mask}, [size, n_agents]
                ),
                "next": TensorDict({"agents": TensorDict(after, [size, n_agents])}, [size]),
            },
            [size],
        )

    for _ in range(200):
        out = loss(batch(64))
        critic_opt.zero_grad()
        out["loss_critic"].backward()
        critic_opt.step()
        actor_opt.zero_grad()
        out["loss_actor"].backward()
        actor_opt.step()
        updater.step()
    test = batch(256)
    test["agents", "mask"][:] = True
    probs = policy(test)["agents", "logits"].softmax(-1)
    assert probs[..., 2].mean() > 0.8


def test_target_network_warning_is_silenced_by_soft_update():
    torch.manual_seed(0)
    loss = MAMECSLoss(make_policy_network(D, N, hidden_dim=16), AttentionCritic(D, A, N, 16, H))
    SoftUpdate(loss, tau=0.005)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss(transition())


def test_sample_categorical_draws_each_action_at_its_probability():
    """The inverse-CDF sampler of the loss has Categorical's law: per-action frequencies
    within 5 standard errors, never an action of probability 0, int64 of the batch shape."""
    torch.manual_seed(0)
    probs = torch.tensor([[0.5, 0.0, 0.2, 0.3, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
    draws = 200_000
    sample = sample_categorical(probs.expand(draws, 2, 5))
    assert sample.dtype == torch.int64 and sample.shape == (draws, 2)
    freq = F.one_hot(sample, 5).float().mean(0)  # [2, 5]
    stderr = (probs * (1 - probs) / draws).sqrt()
    assert ((freq - probs).abs() <= 5 * stderr + 1e-12).all(), freq
    assert (freq[probs == 0] == 0).all()
