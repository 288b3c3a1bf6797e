"""The masked categorical policy: rollouts, collectors, inactive slots, greedy evaluation."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mamecs.envs import ExplorationConfig, ExplorationEnv
from mamecs.modules import make_actor, make_policy_network

N, D = 6, 9


pytestmark = pytest.mark.usefixtures("one_thread")


def agents_td(mask: torch.Tensor, seed: int = 0) -> TensorDict:
    obs = torch.randn(*mask.shape, D, generator=torch.Generator().manual_seed(seed))
    return TensorDict(
        {"agents": TensorDict({"observation": obs, "mask": mask}, mask.shape)}, mask.shape[:1]
    )


def actor(share_params: bool = True):
    torch.manual_seed(0)
    return make_actor(make_policy_network(D, N, hidden_dim=32, share_params=share_params))


def test_rollout_of_60_steps_with_the_exploration_env():
    env = ExplorationEnv(ExplorationConfig.explore4(raster_resolution=64), num_envs=2, seed=0)
    policy = make_actor(
        make_policy_network(env.config.observation_dim, env.n_agents),
        spec=env.full_action_spec["agents", "action"],
    )
    with torch.no_grad():
        td = env.rollout(60, policy)
    assert td.batch_size == (2, 60)
    action = td["agents", "action"]
    assert action.dtype == torch.int64 and action.shape == (2, 60, 4)
    assert ((action >= 0) & (action < 5)).all()
    assert td["agents", "action_log_prob"].shape == (2, 60, 4)
    assert torch.isfinite(td["agents", "action_log_prob"]).all()


def test_collector_runs_the_policy():
    env = ExplorationEnv(ExplorationConfig.explore16(raster_resolution=64), num_envs=2, seed=1)
    policy = make_actor(make_policy_network(env.config.observation_dim, env.n_agents))
    collector = Collector(
        env, policy, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    mask = batch["agents", "mask"]
    assert not mask.all()  # 4 of 16 slots filled at the start
    assert (batch["agents", "action"][~mask] == 0).all()


@pytest.mark.parametrize("share_params", [True, False])
def test_inactive_agents_act_0_with_log_prob_and_entropy_0(share_params):
    mask = torch.rand(64, N, generator=torch.Generator().manual_seed(0)) < 0.5
    policy = actor(share_params)
    td = policy(agents_td(mask))
    action, log_prob, logits = (
        td["agents", key] for key in ("action", "action_log_prob", "logits")
    )
    assert action.shape == (64, N) and action.dtype == torch.int64
    assert (action[~mask] == 0).all() and (log_prob[~mask] == 0).all()
    assert torch.isfinite(logits).all()
    dist = torch.distributions.Categorical(logits=logits)
    assert (dist.entropy()[~mask] == 0).all()
    assert (action[mask] != 0).any()  # active agents do sample
    # Inactive logits are constants: no gradient flows to them.
    log_prob[~mask].sum().backward()
    assert all(p.grad is None or (p.grad == 0).all() for p in policy.parameters())


def test_per_agent_parameters_differ_between_slots():
    policy = actor(share_params=False)
    td = agents_td(torch.ones(1, N, dtype=torch.bool))
    td["agents", "observation"] = td["agents", "observation"][:, :1].expand(1, N, D).clone()
    logits = policy(td)["agents", "logits"]
    assert not torch.allclose(logits[0, 0], logits[0, 1])


def test_deterministic_mode_is_the_argmax():
    policy = actor()
    mask = torch.ones(32, N, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(agents_td(mask, seed=3))
    assert (td["agents", "action"] == td["agents", "logits"].argmax(-1)).all()
