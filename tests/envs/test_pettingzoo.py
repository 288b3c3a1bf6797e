"""PettingZoo Parallel API over the exploration core: API rules, seeds, equivalence, life cycle."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.pettingzoo import ExplorationParallelEnv

FAST = {"raster_resolution": 64}  # the API tests check bookkeeping, not coverage accuracy
# possible_agents is an upper bound (arrivals are skipped while arrival points are occupied),
# so PettingZoo's test always warns that not every possible agent finished.
EXPECTED_WARNING = "No agents present but not all possible_agents are terminated or truncated"


def random_actions(env: ExplorationParallelEnv, rng: np.random.Generator) -> dict[str, Any]:
    """An action for every live agent, from ``rng`` (reproducible, unlike space.sample())."""
    if env.config.action_type == "discrete":
        return {a: int(rng.integers(env.config.n_actions)) for a in env.agents}
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


def run_episode(env: ExplorationParallelEnv, seed: int, action_seed: int) -> list[tuple]:
    """Every (observations, rewards, terminations, truncations, infos) of one episode."""
    rng = np.random.default_rng(action_seed)
    steps = [env.reset(seed=seed)]
    while not env._episode_over:
        steps.append(env.step(random_actions(env, rng)))
    return steps


def assert_same_steps(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for step_a, step_b in zip(a, b, strict=True):
        for dict_a, dict_b in zip(step_a, step_b, strict=True):
            assert list(dict_a) == list(dict_b)
            for key in dict_a:
                if isinstance(dict_a[key], np.ndarray):
                    np.testing.assert_array_equal(dict_a[key], dict_b[key])
                else:
                    assert dict_a[key] == dict_b[key]


# ---------------------------------------------------------------------- PettingZoo's own tests
@pytest.mark.parametrize(
    "config",
    [
        ExplorationConfig.explore4(**FAST),
        ExplorationConfig.explore16(**FAST),
        ExplorationConfig.explore16(lifetime=8, **FAST),
        ExplorationConfig.explore16(action_type="continuous", lifetime=10, **FAST),
    ],
    ids=["explore4", "explore16", "explore16-lifetime8", "explore16-continuous-lifetime10"],
)
def test_parallel_api(config: ExplorationConfig) -> None:
    env = ExplorationParallelEnv(config)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=100)
    # Its dict-key checks ("Live agent was not given ...", "... was dead last turn") only warn.
    unexpected = {str(w.message) for w in caught} - {EXPECTED_WARNING}
    assert not unexpected


@pytest.mark.parametrize("action_type", ["discrete", "continuous"])
def test_parallel_seed(action_type: str) -> None:
    parallel_seed_test(
        lambda: ExplorationParallelEnv(
            ExplorationConfig.explore16(action_type=action_type, lifetime=8, **FAST)
        )
    )


def test_same_seed_same_episode_and_other_seed_differs() -> None:
    config = ExplorationConfig.explore16(lifetime=8, **FAST)
    env, other = ExplorationParallelEnv(config), ExplorationParallelEnv(config)
    first = run_episode(env, seed=5, action_seed=0)
    assert_same_steps(first, run_episode(env, seed=5, action_seed=0))  # same env, again
    assert_same_steps(first, run_episode(other, seed=5, action_seed=0))  # a fresh env
    with pytest.raises(AssertionError):
        assert_same_steps(first, run_episode(other, seed=6, action_seed=0))


def test_a_seeded_reset_seeds_the_spaces_of_agents_yet_to_arrive() -> None:
    """PettingZoo's seed test seeds the spaces of the agents present at reset only; those who
    arrive later sample from spaces the reset seeded."""
    config = ExplorationConfig.explore16(**FAST)
    late = config.n_agents_initial  # the first agent of the first arrival wave
    draws = []
    for env in (ExplorationParallelEnv(config), ExplorationParallelEnv(config)):
        env.reset(seed=7)
        agent = env.possible_agents[late]
        assert agent not in env.agents
        draws.append(
            [env.action_space(agent).sample() for _ in range(8)]
            + [env.observation_space(agent).sample() for _ in range(2)]
        )
    for a, b in zip(*draws, strict=True):
        np.testing.assert_array_equal(a, b)
    env.reset(seed=8)
    assert [env.action_space(env.possible_agents[late]).sample() for _ in range(8)] != draws[0][:8]


# ---------------------------------------------------------------------- the same simulation
@pytest.mark.parametrize(
    "overrides",
    [{}, {"lifetime": 8}, {"action_type": "continuous", "lifetime": 10}],
    ids=["default", "lifetime8", "continuous-lifetime10"],
)
def test_same_trajectory_as_core_env(overrides: dict[str, Any]) -> None:
    config = ExplorationConfig.explore16(**overrides)
    seed = 11
    pz = ExplorationParallelEnv(config)
    core = ExplorationEnv(config, num_envs=1)
    core.set_seed(seed)
    td = core.reset()
    obs, infos = pz.reset(seed=seed)
    rng = np.random.default_rng(3)
    n, discrete = config.n_agents_max, config.action_type == "discrete"

    def check_live(obs: dict[str, np.ndarray], infos: dict[str, dict], td) -> None:
        ids = td["agents", "id"][0]
        live = {f"robot_{int(ids[s])}": s for s in torch.nonzero(td["agents", "mask"][0]).flatten()}
        assert set(pz.agents) == set(live)
        for agent, slot in live.items():
            assert infos[agent]["slot"] == slot
            np.testing.assert_array_equal(obs[agent], td["agents", "observation"][0, slot].numpy())

    check_live(obs, infos, td)
    arrived_late = departed_early = 0
    for t in range(1, config.max_steps + 1):
        # The same action for each slot in both: random for live slots, 0 for empty ones.
        mask = td["agents", "mask"][0].numpy()
        if discrete:
            per_slot = rng.integers(config.n_actions, size=n) * mask
            action = torch.as_tensor(per_slot, dtype=torch.int64)[None]
        else:
            per_slot = rng.uniform(-1, 1, (n, 2)).astype(np.float32) * mask[:, None]
            action = torch.as_tensor(per_slot)[None]
        slot_of = {a: pz._slot_of[a] for a in pz.agents}
        actions = {a: per_slot[s] if not discrete else int(per_slot[s]) for a, s in slot_of.items()}
        td.set(("agents", "action"), action)
        td = core.step(td)["next"]
        obs, rewards, terms, truncs, infos = pz.step(actions)

        reward = td["agents", "reward"][0, :, 0]
        departed = td["agents", "departed"][0, :, 0]
        for agent, slot in slot_of.items():  # the agents that acted this step
            assert rewards[agent] == float(reward[slot])
            assert terms[agent] == bool(departed[slot])
            departed_early += terms[agent] and t < config.max_steps
        for agent in set(rewards) - set(slot_of):  # the newcomers
            assert rewards[agent] == 0.0 and not terms[agent]
            arrived_late += 1
        assert all(v == bool(td["truncated"]) for v in truncs.values())
        if t < config.max_steps:
            check_live(obs, infos, td)
        for key in ("exploration_rate", "collisions", "obstacle_collisions", "new_area"):
            assert all(info[key] == float(td[key][0]) for info in infos.values())
    assert pz.agents == [] and bool(td["truncated"])
    assert infos[next(iter(infos))]["exploration_rate"] == float(td["exploration_rate"][0])
    assert arrived_late > 0
    assert (departed_early > 0) == ("lifetime" in overrides)


# ---------------------------------------------------------------------- the life cycle
def test_agents_join_every_wave_and_never_return() -> None:
    config = ExplorationConfig.explore16(lifetime=8, **FAST)
    env = ExplorationParallelEnv(config)
    rng = np.random.default_rng(0)
    obs, infos = env.reset(seed=2)
    assert env.agents == ["robot_0", "robot_1", "robot_2", "robot_3"]
    assert set(obs) == set(infos) == set(env.agents)
    born = dict.fromkeys(env.agents, 0)
    finished: set[str] = set()
    freed_slots: set[int] = set()
    reused_slot = False
    for t in range(1, config.max_steps + 1):
        before = list(env.agents)
        old_slots = {a: env._slot_of[a] for a in before}
        out = env.step(random_actions(env, rng))
        obs, rewards, terms, truncs, infos = out
        new = [a for a in obs if a not in before]
        # Every dict holds exactly the agents of before the step plus the newcomers.
        for d in out:
            assert list(d) == before + new
        assert not finished & set(obs), "a finished agent came back"
        # Arrivals come in waves, every arrival_every steps, at most arrivals_per_wave at a time.
        assert not new or (t % config.arrival_every == 0 and t < config.max_steps)
        assert len(new) <= config.arrivals_per_wave
        assert [int(a.split("_")[1]) for a in new] == list(range(len(born), len(born) + len(new)))
        for a in new:
            assert rewards[a] == 0.0 and not terms[a]
            born[a] = t
            reused_slot |= infos[a]["slot"] in freed_slots
        # A battery lasts `lifetime` steps; the departed agent's last observation is zeros.
        for a in before:
            assert terms[a] == (t - born[a] == config.lifetime)
            if terms[a]:
                assert not obs[a].any()
                # A freed slot is taken from the next step on, never in the same step.
                assert old_slots[a] not in {infos[b]["slot"] for b in new}
                freed_slots.add(old_slots[a])
        finished |= {a for a in before if terms[a] or truncs[a]}
        assert set(env.agents) == (set(before) | set(new)) - finished
        if t < config.max_steps:
            assert not any(truncs.values())
    assert env.agents == [] and all(truncs.values())
    assert len(born) > 8, "agents should have kept arriving"
    assert reused_slot, "a later arrival should have taken a slot freed by a departure"
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_agents_list_can_empty_before_the_end_and_refill() -> None:
    # Agents that stay at their arrival points block the next waves; with a short battery all
    # of them leave at once. The episode (the core's) goes on and later waves refill it.
    env = ExplorationParallelEnv(ExplorationConfig.explore16(lifetime=10, **FAST))
    env.reset(seed=0)
    counts = []
    while not env._episode_over:
        env.step({})
        counts.append(len(env.agents))
    assert counts[9] == 0 and counts[11] == 2


def test_unknown_dead_or_unborn_agents_and_bad_actions_raise() -> None:
    env = ExplorationParallelEnv(ExplorationConfig.explore16(lifetime=8, **FAST))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="robot_99"):
        env.step({"robot_99": 0})
    with pytest.raises(ValueError, match="robot_7"):  # not arrived yet
        env.step({"robot_0": 1, "robot_7": 0})
    with pytest.raises(ValueError, match="'not_a_robot'"):
        env.step({"not_a_robot": 0})
    with pytest.raises(ValueError, match="robot_2"):
        env.step({"robot_2": 5})
    with pytest.raises(ValueError, match="robot_2"):
        env.step({"robot_2": 1.5})
    rng = np.random.default_rng(0)
    for _ in range(8):
        env.step(random_actions(env, rng))
    assert "robot_0" not in env.agents  # its battery ran out at step 8
    with pytest.raises(ValueError, match="robot_0"):
        env.step({"robot_0": 0})

    cont = ExplorationParallelEnv(ExplorationConfig.explore4(action_type="continuous", **FAST))
    cont.reset(seed=0)
    with pytest.raises(ValueError, match="robot_1"):
        cont.step({"robot_1": np.array([0.0, 2.0])})
    with pytest.raises(ValueError, match="robot_1"):
        cont.step({"robot_1": np.zeros(3)})


def test_missing_actions_mean_stay() -> None:
    config = ExplorationConfig.explore4(**FAST)
    implicit, explicit = ExplorationParallelEnv(config), ExplorationParallelEnv(config)
    implicit.reset(seed=4)
    explicit.reset(seed=4)
    for _ in range(5):
        a = implicit.step({"robot_0": 1})
        b = explicit.step({"robot_0": 1, "robot_1": 0, "robot_2": 0, "robot_3": 0})
        assert_same_steps([a], [b])


# ---------------------------------------------------------------------- spaces, state, render
@pytest.mark.parametrize("action_type", ["discrete", "continuous"])
def test_spaces_and_state(action_type: str) -> None:
    import gymnasium

    config = ExplorationConfig.explore16(action_type=action_type, **FAST)
    env = ExplorationParallelEnv(config)
    assert len(env.possible_agents) == config.max_agents_per_episode
    assert env.possible_agents[:2] == ["robot_0", "robot_1"]
    space = env.action_space("robot_3")
    if action_type == "discrete":
        assert isinstance(space, gymnasium.spaces.Discrete) and space.n == 5
    else:
        assert isinstance(space, gymnasium.spaces.Box) and space.shape == (2,)
        assert space.dtype == np.float32 and (space.low == -1).all() and (space.high == 1).all()
    obs, _ = env.reset(seed=0)
    for agent, o in obs.items():
        assert env.observation_space(agent).contains(o)
        assert o.shape == (config.observation_dim,) and o.dtype == np.float32
    state = env.state()
    assert env.state_space.contains(state)
    assert state.shape == (config.n_agents_max * config.observation_dim,)
    np.testing.assert_array_equal(state[: config.observation_dim], obs["robot_0"])
    env.close()


def test_render() -> None:
    env = ExplorationParallelEnv(ExplorationConfig.explore4(**FAST))
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render"):
        assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        ExplorationParallelEnv(render_mode="human")
    env = ExplorationParallelEnv(ExplorationConfig.explore4(**FAST), render_mode="rgb_array")
    env.reset(seed=0)
    env.step({a: 1 for a in env.agents})
    try:
        frame = env.render()
    except (ImportError, ModuleNotFoundError) as err:
        pytest.skip(f"rendering unavailable: {err}")
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3
