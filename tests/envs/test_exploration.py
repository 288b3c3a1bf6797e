"""Invariants of the batched exploration environment, as property tests over seeds and actions."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from mamecs.envs import ExplorationConfig, ExplorationEnv
from mamecs.envs.geometry import union_area

FAST = {"raster_resolution": 64}
# The invariants hold for both implementations of the step (tests/envs/test_kernels.py
# compares them with each other); the other tests use the default, numba on the CPU.
BACKENDS = ["torch", "numba"]


def random_actions(env: ExplorationEnv, gen: torch.Generator) -> torch.Tensor:
    if env.config.action_type == "discrete":
        return torch.randint(0, env.config.n_actions, (env.num_envs, env.n_agents), generator=gen)
    return torch.rand(env.num_envs, env.n_agents, 2, generator=gen) * 2 - 1


def toward_center(env: ExplorationEnv) -> torch.Tensor:
    """Discrete actions that walk every agent toward the map's center, off the arrival points."""
    offset = env.config.map_size / 2 - env.pos
    along_x = offset[..., 0].abs() >= offset[..., 1].abs()
    x_action = torch.where(offset[..., 0] > 0, 1, 2)
    y_action = torch.where(offset[..., 1] > 0, 3, 4)
    return torch.where(along_x, x_action, y_action)


def run(env: ExplorationEnv, actions_fn, steps: int):
    """Steps the env, yielding (before, after) for each step; ``after`` is the next state."""
    td = env.reset()
    for _ in range(steps):
        td.set(("agents", "action"), actions_fn(env))
        out = env.step(td)["next"]
        yield td, out
        td = out


def play(env: ExplorationEnv, actions_fn, steps: int):
    """Runs ``steps`` steps and returns the last next-state."""
    return list(run(env, actions_fn, steps))[-1][1]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("preset", ["explore4", "explore16"])
@pytest.mark.parametrize("action_type", ["discrete", "continuous"])
def test_specs_match_rollouts(preset, action_type, backend):
    config = getattr(ExplorationConfig, preset)(action_type=action_type, **FAST)
    check_env_specs(ExplorationEnv(config, num_envs=3, seed=0, backend=backend))


seeds = st.integers(0, 2**31 - 1)


@settings(max_examples=12)
@given(
    seeds,
    st.sampled_from(["explore4", "explore16"]),
    st.sampled_from(["discrete", "continuous"]),
    st.sampled_from([(60, 60), (30, 12)]),  # (max_steps, lifetime): departures mid-episode too
    st.sampled_from(BACKENDS),
)
def test_episode_invariants(seed, preset, action_type, horizon, backend):
    max_steps, lifetime = horizon
    config = getattr(ExplorationConfig, preset)(
        action_type=action_type, max_steps=max_steps, lifetime=lifetime, **FAST
    )
    env = ExplorationEnv(config, num_envs=3, seed=seed, backend=backend)
    gen = torch.Generator().manual_seed(seed)
    low, high = config.body_radius, config.map_size - config.body_radius
    previous_rate = env.reset()["exploration_rate"]
    for t, (before, after) in enumerate(
        run(env, lambda e: random_actions(e, gen), config.max_steps)
    ):
        rate = after["exploration_rate"]
        assert ((rate >= 0) & (rate <= 1)).all()
        assert (rate >= previous_rate - 1e-6).all(), "exploration rate decreased"
        previous_rate = rate
        active = after["agents", "mask"]
        inside = (env.pos >= low - 1e-6) & (env.pos <= high + 1e-6)
        assert inside.all(-1)[active].all(), "an agent left the map"
        was_active = before["agents", "mask"]
        reward = after["agents", "reward"].squeeze(-1)
        assert (reward[~was_active] == 0).all(), "an empty slot was rewarded"
        assert (after["agents", "observation"][~active] == 0).all(), "an empty slot observes"
        gains = after["agents", "info_gain"].squeeze(-1) * config.disc_area
        assert torch.allclose(gains.sum(1), after["new_area"], atol=1e-6)
        done = after["done"].squeeze(-1)
        assert bool(done.all()) == (t == config.max_steps - 1), "the episode must end at max_steps"
        assert (after["agents", "done"].squeeze(-1) == done[:, None]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_agent_gains_add_up_to_the_growth_of_the_explored_area(backend):
    env = ExplorationEnv(ExplorationConfig.explore16(), num_envs=4, seed=3, backend=backend)
    gen = torch.Generator().manual_seed(3)
    m, _ = env.config.obstacle_stage()
    area = env.config.map_size**2
    checked = 0
    for before, after in run(env, lambda e: random_actions(e, gen), env.config.max_steps):
        growth = (after["exploration_rate"] - before["exploration_rate"]) * area
        t = int(env.step_count[0])
        gains = after["agents", "info_gain"].squeeze(-1).sum(1) * env.config.disc_area
        # Arrivals and new obstacles also reveal area, credited to nobody: skip those steps.
        if t % env.config.arrival_every and t % m:
            assert torch.allclose(gains, growth, atol=1e-6)
            checked += 1
    assert checked > 30


def test_arrivals_follow_the_schedule():
    config = ExplorationConfig.explore16()
    env = ExplorationEnv(config, num_envs=2, seed=0)
    counts = [int(env.reset()["agents", "mask"].sum(1).min())]
    for _, after in run(env, toward_center, 40):
        counts.append(int(after["agents", "mask"].sum(1).min()))
    assert counts[0] == config.n_agents_initial
    for t in range(1, len(counts)):
        expected = min(counts[t - 1] + (2 if t % config.arrival_every == 0 else 0), 16)
        assert counts[t] == expected, f"step {t}: {counts}"
    assert counts[-1] == 16


def test_arrival_points_that_are_occupied_are_skipped():
    env = ExplorationEnv(ExplorationConfig.explore16(), num_envs=2, seed=0)
    stay = torch.zeros(2, 16, dtype=torch.int64)
    counts = [int(out["agents", "mask"].sum(1).max()) for _, out in run(env, lambda e: stay, 8)]
    assert counts == [4] * 8  # the initial agents sit on all four points


def test_agents_leave_after_their_life_cycle_and_never_return():
    env = ExplorationEnv(ExplorationConfig.explore16(lifetime=10), num_envs=2, seed=1)
    seen_ids: set[int] = set()
    gone: set[int] = set()
    for _, after in run(env, toward_center, 40):
        ids = after["agents", "id"][0][after["agents", "mask"][0]].tolist()
        assert not gone & set(ids), "a departed agent came back"
        departed = after["agents", "departed"][0].squeeze(-1)
        gone |= set(after["agents", "id"][0][departed].tolist())
        seen_ids |= set(ids)
        assert (env.age[env.active] < 10).all()
    assert gone, "no agent departed"


def test_obstacles_spawn_on_schedule_and_never_on_an_agent():
    config = ExplorationConfig.explore16(progress=1.0, **FAST)  # (m, n) = (5, 1)
    env = ExplorationEnv(config, num_envs=8, seed=5)
    env.reset()
    count = env.obstacle_active.sum(1).clone()
    assert (count == config.n_obstacles_initial).all()
    gen = torch.Generator().manual_seed(5)
    gap = config.body_radius + config.obstacle_radius
    for _ in run(env, lambda e: random_actions(e, gen), 59):
        new = env.obstacle_active.sum(1)
        t = int(env.step_count[0])
        assert ((new - count) == (1 if t % 5 == 0 else 0)).all()
        fresh = env.obstacle_active & ~(torch.arange(env.n_obstacles) < count[:, None])
        dist = torch.cdist(env.obstacles, env.pos)
        near = (dist < gap) & env.active[:, None, :] & fresh[..., None]
        assert not near.any(), "an obstacle spawned on an agent"
        count = new


def test_same_seed_same_rollout_and_different_seed_differs():
    def rollout(seed):
        env = ExplorationEnv(ExplorationConfig.explore16(**FAST), num_envs=2, seed=seed)
        gen = torch.Generator().manual_seed(0)
        return torch.stack(
            [o["agents", "observation"] for _, o in run(env, lambda e: random_actions(e, gen), 30)]
        )

    assert torch.equal(rollout(7), rollout(7))
    assert not torch.equal(rollout(7), rollout(8))


@pytest.mark.parametrize("backend", BACKENDS)
def test_partial_reset_leaves_the_other_environments_untouched(backend):
    env = ExplorationEnv(ExplorationConfig.explore16(**FAST), num_envs=3, seed=2, backend=backend)
    gen = torch.Generator().manual_seed(2)
    out = play(env, lambda e: random_actions(e, gen), 10)
    kept = {k: v.clone() for k, v in vars(env).items() if isinstance(v, torch.Tensor)}
    cells = env.raster.covered_grid()
    reset = out.clone()
    reset.set("_reset", torch.tensor([[False], [True], [False]]))
    fresh = env.reset(reset)
    assert fresh["exploration_rate"][0] == out["exploration_rate"][0]
    assert int(env.step_count[1]) == 0 and int(env.step_count[0]) == 10
    for name, value in kept.items():
        now = getattr(env, name)
        if now.shape[:1] == (3,):
            assert torch.equal(now[[0, 2]], value[[0, 2]]), name
    assert torch.equal(env.raster.covered_grid()[[0, 2]], cells[[0, 2]])
    assert torch.equal(fresh["agents", "observation"][[0, 2]], out["agents", "observation"][[0, 2]])


def test_the_path_logs_every_disc_in_step_and_after_a_partial_reset():
    env = ExplorationEnv(ExplorationConfig.explore16(**FAST), num_envs=3, seed=4)
    gen = torch.Generator().manual_seed(4)

    def logged_now():
        t = env.step_count.clamp(max=env.config.max_steps)
        rows = torch.arange(env.num_envs)
        assert torch.equal(env.path[rows, t], env.pos)
        assert torch.equal(env.path_active[rows, t] & env.active, env.active)

    td = play(env, lambda e: random_actions(e, gen), 5)  # in step: the sliced log
    logged_now()
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    td = env.reset(td)
    logged_now()
    for _ in range(3):  # out of step: the scattered log
        td.set(("agents", "action"), random_actions(env, gen))
        td = env.step(td)["next"]
        logged_now()
    assert env.step_count.tolist() == [8, 3, 8]


@pytest.mark.parametrize("backend", BACKENDS)
def test_collision_rules(backend):
    config = ExplorationConfig.explore4(contact_force=0.0, **FAST)
    env = ExplorationEnv(config, num_envs=1, seed=0, backend=backend)
    td = env.reset()
    r = env.config.body_radius
    # A pair of agents 1.9 r apart, an agent 1.5 r from an obstacle, one touching the top wall.
    env.pos[0] = torch.tensor([[0.5, 0.5], [0.5 + 1.9 * r, 0.5], [0.2, 0.2], [0.8, 1.0 - r]])
    env.vel.zero_()
    env.obstacle_active[0] = False
    env.obstacle_active[0, 0] = True
    env.obstacles[0, 0] = torch.tensor([0.2 + 1.5 * r, 0.2])
    out = env.step(td.set(("agents", "action"), torch.zeros(1, 4, dtype=torch.int64)))["next"]
    assert float(out["collisions"][0]) == 3  # the pair counts once
    assert float(out["obstacle_collisions"][0]) == 1
    reward = out["agents", "reward"][0, :, 0] - out["agents", "info_gain"][0, :, 0]
    # Each agent collided once: F(S_inter) <= r2 = 3, plus r_coll = -10.
    assert (reward <= 3.0 + env.config.collision_reward + 1e-5).all()
    apart = ExplorationEnv(ExplorationConfig.explore4(**FAST), num_envs=1, seed=0, backend=backend)
    td = apart.reset()
    apart.pos[0] = torch.tensor([[0.3, 0.3], [0.3 + 2.01 * r, 0.3], [0.6, 0.6], [0.7, 0.7]])
    apart.obstacle_active.zero_()
    out = apart.step(td.set(("agents", "action"), torch.zeros(1, 4, dtype=torch.int64)))["next"]
    assert float(out["collisions"][0]) == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_exploration_rate_matches_the_exact_union_of_discs_and_obstacles(backend):
    env = ExplorationEnv(ExplorationConfig.explore16(), num_envs=2, seed=11, backend=backend)
    gen = torch.Generator().manual_seed(11)
    out = play(env, lambda e: random_actions(e, gen), env.config.max_steps)
    r, ro = env.config.exploration_radius, env.config.obstacle_radius
    for b in range(2):
        discs = env.path[b][env.path_active[b]].double().numpy()
        obstacles = env.obstacles[b][env.obstacle_active[b]].double().numpy()
        centers = np.concatenate([discs, obstacles])
        radii = np.concatenate([np.full(len(discs), r), np.full(len(obstacles), ro)])
        exact = union_area(centers, radii, box=(0, 0, 1, 1))
        assert abs(float(out["exploration_rate"][b]) - exact) * 100 <= 0.1


def test_bad_actions_are_rejected_with_the_reason():
    env = ExplorationEnv(ExplorationConfig.explore4(**FAST), num_envs=2, seed=0)
    td = env.reset()
    wrong_slots = TensorDict(
        {"agents": TensorDict({"action": torch.zeros(2, 3, dtype=torch.int64)}, batch_size=[2])},
        batch_size=[2],
    )
    with pytest.raises(ValueError, match="shape"):
        env._step(wrong_slots)
    with pytest.raises(TypeError, match="integer"):
        env.step(td.clone().set(("agents", "action"), torch.zeros(2, 4)))
    with pytest.raises(ValueError, match=r"\[0, 5\)"):
        env.step(td.clone().set(("agents", "action"), torch.full((2, 4), 5)))
    cont = ExplorationEnv(ExplorationConfig.explore4(action_type="continuous", **FAST), num_envs=2)
    td = cont.reset()
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        cont.step(td.clone().set(("agents", "action"), torch.full((2, 4, 2), 2.0)))
    with pytest.raises(ValueError, match="finite"):
        cont.step(td.clone().set(("agents", "action"), torch.full((2, 4, 2), math.nan)))


def test_progress_moves_the_obstacle_curriculum():
    env = ExplorationEnv(ExplorationConfig.explore4(**FAST), num_envs=1)
    assert env.config.obstacle_stage() == (20, 4)
    env.set_progress(0.5)
    assert env.config.obstacle_stage() == (10, 2)
    env.set_progress(1.0)
    assert env.config.obstacle_stage() == (5, 1)
    with pytest.raises(ValueError, match="progress"):
        env.set_progress(1.5)
