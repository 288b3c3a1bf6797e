import math

import pytest
import torch

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.heuristics import FrontierPolicy, RandomPolicy, run_episodes

RES = 128  # coarser coverage raster than the default 256: 4x less work, same behaviour
PRESETS = ("explore4", "explore16")


pytestmark = pytest.mark.usefixtures("one_thread")


def make_env(preset: str = "explore4", num_envs: int = 4, seed: int = 0, **overrides):
    config = getattr(ExplorationConfig, preset)(raster_resolution=RES, **overrides)
    return ExplorationEnv(config, num_envs=num_envs, seed=seed)


def check_action(env: ExplorationEnv, action: torch.Tensor) -> None:
    b, n = env.num_envs, env.n_agents
    if env.config.action_type == "discrete":
        assert action.shape == (b, n) and action.dtype == torch.int64
        assert ((action >= 0) & (action < env.config.n_actions)).all()
    else:
        assert action.shape == (b, n, 2) and action.dtype.is_floating_point
        assert torch.isfinite(action).all() and (action.abs() <= 1.0).all()


@pytest.mark.parametrize("action_type", ["discrete", "continuous"])
@pytest.mark.parametrize("make_policy", [RandomPolicy, FrontierPolicy], ids=["random", "frontier"])
def test_policies_write_valid_actions_and_roll_out(action_type, make_policy):
    env = make_env("explore16", num_envs=3, action_type=action_type)
    policy = make_policy(env)
    td = env.reset()
    out = policy(td)
    assert out is td
    check_action(env, td["agents", "action"])
    # The env validates every action it is given (shape, dtype, range): a full rollout passes.
    rollout = env.rollout(60, policy)
    assert rollout.batch_size == (3, 60)
    assert rollout["next", "done"][:, -1].all()
    check_action(env, rollout["agents", "action"][:, -1])


def test_random_policy_is_seeded_by_its_own_generator():
    env = make_env(num_envs=2, action_type="continuous")
    first = RandomPolicy(env, seed=3)(env.reset())["agents", "action"].clone()
    again = RandomPolicy(env, seed=3)(env.reset())["agents", "action"]
    other = RandomPolicy(env, seed=4)(env.reset())["agents", "action"]
    assert torch.equal(first, again) and not torch.equal(first, other)


def test_auction_gives_a_contested_target_to_the_nearer_agent():
    env = make_env(num_envs=1)
    policy = FrontierPolicy(env, coarse=16, claim_radius=0.0)
    env.reset()
    cells = torch.ones(1, RES, RES, dtype=torch.bool)  # row = y, col = x
    # Everything covered but two coarse cells: A left of B, same row.
    per = RES // 16
    row, col_a, col_b = 8, 4, 12
    cells[0, row * per : (row + 1) * per, col_a * per : (col_a + 1) * per] = False
    cells[0, row * per : (row + 1) * per, col_b * per : (col_b + 1) * per] = False
    env.raster.load_grid(cells)
    target_a, target_b = row * 16 + col_a, row * 16 + col_b
    env.active[:] = torch.tensor([[True, True, False, False]])
    env.vel.zero_()
    for near, far in ((0, 1), (1, 0)):  # both prefer A; slot order must not matter
        env.pos[0, near] = torch.tensor([0.35, 0.52])
        env.pos[0, far] = torch.tensor([0.45, 0.52])
        choice, has_target = policy.assign()
        assert has_target[0, :2].all() and not has_target[0, 2:].any()
        assert choice[0, near] == target_a and choice[0, far] == target_b


def test_auction_spreads_a_full_team_over_distinct_targets():
    env = make_env("explore16", num_envs=4)
    policy = FrontierPolicy(env, auction_rounds=env.n_agents)
    td = env.reset()
    for _ in range(26):  # 16 agents by step 24
        td = env.step(policy(td))["next"]
    choice, has_target = policy.assign()
    assert (env.active.sum(1) == 16).all() and has_target[env.active].all()
    for b in range(env.num_envs):
        held = choice[b][env.active[b]]
        assert held.unique().numel() == held.numel()


def test_run_episodes_trims_batches_to_the_episode_count():
    env = make_env(num_envs=3)
    metrics = run_episodes(env, RandomPolicy(env, seed=0), episodes=5)  # two rollouts of 3
    keys = {"exploration_rate", "collisions", "obstacle_collisions", "reward", "success"}
    assert set(metrics) == keys
    assert all(v.shape == (5,) for v in metrics.values())
    assert metrics["success"].dtype == torch.bool
    rate, hits = metrics["exploration_rate"], metrics["obstacle_collisions"]
    assert ((rate > 0) & (rate <= 1)).all() and torch.isfinite(metrics["reward"]).all()
    assert torch.equal(metrics["success"], (hits == 0) & (rate >= 0.9))


@pytest.mark.parametrize("preset", PRESETS)
def test_frontier_explores_more_than_random_beyond_chance(preset):
    episodes = 32
    results = {}
    for name, make_policy in (
        ("random", lambda e: RandomPolicy(e, seed=0)),
        ("frontier", FrontierPolicy),
    ):
        env = make_env(preset, num_envs=episodes, seed=0)  # same seed: same initial maps
        results[name] = run_episodes(env, make_policy(env), episodes)
    rand, front = results["random"]["exploration_rate"], results["frontier"]["exploration_rate"]
    stderr = math.sqrt((rand.var() + front.var()).item() / episodes)
    gap = (front.mean() - rand.mean()).item()
    assert gap > 5 * stderr, f"frontier {front.mean():.3f} vs random {rand.mean():.3f}"
    # Steering around walls, obstacles and teammates: far fewer collisions than random.
    assert results["frontier"]["collisions"].mean() < 0.1 * results["random"]["collisions"].mean()
