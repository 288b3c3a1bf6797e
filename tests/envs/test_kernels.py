"""The compiled CPU kernels against the torch code they replace, on the same inputs."""

import pytest
import torch

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.coverage import CoverageRaster
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.kernels import MAX_DISCS, resolve_backend

RASTERS = [  # (envs, discs, resolution, largest radius, box)
    (48, 16, 256, 0.04, (0.0, 0.0, 1.0, 1.0)),
    (16, 7, 97, 0.07, (-0.3, 0.2, 1.1, 1.9)),  # cells not square, box off the origin
    (8, 40, 64, 0.05, (0.0, 0.0, 1.0, 1.0)),  # crowded: many cells claimed twice at once
]


def twin_rasters(envs, resolution, radius, box):
    return [
        CoverageRaster(envs, resolution, box=box, max_radius=radius, backend=backend)
        for backend in ("torch", "numba")
    ]


@pytest.mark.parametrize("envs, discs, resolution, radius, box", RASTERS)
def test_stamp_and_patch_equal_the_torch_raster(envs, discs, resolution, radius, box):
    reference, compiled = twin_rasters(envs, resolution, radius, box)
    gen = torch.Generator().manual_seed(resolution)
    low, span = torch.tensor(box[:2]), torch.tensor(box[2:]) - torch.tensor(box[:2])
    unit = torch.rand(envs, discs, 2, generator=gen)
    offsets = torch.linspace(-0.2, 0.2, 7)
    shared = 0
    for _ in range(25):
        # Some discs wander past the box, whose cells outside it must stay untouched.
        unit = (unit + 0.05 * torch.randn(unit.shape, generator=gen)).clamp(-0.1, 1.1)
        centers = low + unit * span
        active = torch.rand(envs, discs, generator=gen) < 0.8
        r = radius * (0.3 + 0.7 * torch.rand((), generator=gen).item())
        new_ref, seen_ref = reference.stamp(centers, active, r)
        new, seen = compiled.stamp(centers, active, r)
        assert torch.equal(compiled.cells, reference.cells)
        assert torch.equal(compiled.covered_cells, reference.covered_cells)
        torch.testing.assert_close(new, new_ref, rtol=0, atol=1e-7)
        assert torch.equal(seen, seen_ref)
        patch = compiled.known_around(centers, offsets)
        assert torch.equal(patch, reference.known_around(centers, offsets))
        shared += int((reference.map_cells() > 1).sum())
    assert shared > 0  # the 1/k shares were exercised


def test_more_discs_than_the_claim_flag_holds_take_the_torch_path():
    reference, compiled = twin_rasters(2, 32, 0.05, (0.0, 0.0, 1.0, 1.0))
    centers = torch.rand(2, MAX_DISCS + 4, 2, generator=torch.Generator().manual_seed(0))
    active = torch.ones(2, MAX_DISCS + 4, dtype=torch.bool)
    new, _ = compiled.stamp(centers, active, 0.05)
    assert torch.equal(new, reference.stamp(centers, active, 0.05)[0])
    assert torch.equal(compiled.cells, reference.cells)


def rollout_states(config, steps=30, envs=24, seed=0):
    """An env after each of ``steps`` random steps (torch backend), for kernel inputs."""
    env = ExplorationEnv(config, num_envs=envs, seed=seed, backend="torch")
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    for _ in range(steps):
        if config.action_type == "discrete":
            action = torch.randint(0, config.n_actions, (envs, env.n_agents), generator=gen)
        else:
            action = torch.rand(envs, env.n_agents, 2, generator=gen) * 2 - 1
        td["agents", "action"] = action
        td = env.step(td)["next"]
        yield env, action


CONFIGS = [
    ExplorationConfig.explore16(),
    ExplorationConfig.explore4(body_radius=0.06, raster_resolution=97, patch_size=5),
    ExplorationConfig.explore16(action_type="continuous", observed_obstacles=0, contact_force=0.0),
]


@pytest.mark.parametrize("config", CONFIGS, ids=["explore16", "crowded4", "continuous"])
def test_compiled_physics_and_observation_equal_torch_up_to_rounding(config):
    contacts = 0
    for env, action in rollout_states(config):
        force = env._action_force(action) * env.active[..., None]
        saved = env.pos, env.vel
        contacts += int((env._contact_force().abs() > 1e-3).sum())
        wall, agents, obstacles = env._move_compiled(force)
        pos, vel = env.pos, env.vel
        env.pos, env.vel = saved
        wall_ref = env._integrate(force + env._contact_force())
        agents_ref, obstacles_ref = env._collisions()
        torch.testing.assert_close(pos, env.pos, rtol=0, atol=1e-6)
        torch.testing.assert_close(vel, env.vel, rtol=0, atol=1e-5)
        for hits, ref in ((wall, wall_ref), (agents, agents_ref), (obstacles, obstacles_ref)):
            assert torch.equal(hits, ref)
        env.backend = "torch"
        reference = env._observe()
        env.backend = "numba"
        torch.testing.assert_close(env._observe(), reference, rtol=0, atol=1e-6)
        env.backend = "torch"
    if config.contact_force > 0:
        assert contacts > 0  # the soft contact forces were exercised


def test_backends_explore_alike():
    """Trajectories part after a few steps (the contact forces amplify float32 rounding),
    so whole episodes are compared by their statistics."""
    config = ExplorationConfig.explore16(raster_resolution=128)
    rates = {}
    for backend in ("torch", "numba"):
        env = ExplorationEnv(config, num_envs=64, seed=5, backend=backend)
        gen = torch.Generator().manual_seed(5)
        td = env.reset()
        for _ in range(config.max_steps):
            td["agents", "action"] = torch.randint(0, config.n_actions, (64, 16), generator=gen)
            td = env.step(td)["next"]
        rates[backend] = td["exploration_rate"]
    difference = (rates["numba"].mean() - rates["torch"].mean()).abs()
    spread = rates["torch"].std() / 64**0.5
    assert difference < 3 * spread + 1e-3


def test_backend_choice_is_checked():
    assert resolve_backend("auto", torch.device("cpu")) == "numba"
    assert resolve_backend("auto", torch.device("cuda")) == "torch"
    with pytest.raises(ValueError, match="'fast'"):
        resolve_backend("fast", torch.device("cpu"))
    with pytest.raises(ValueError, match="CPU only"):
        resolve_backend("numba", torch.device("cuda"))
    with pytest.raises(ValueError, match="'jit'"):
        ExplorationEnv(num_envs=1, backend="jit")
