"""The compiled CPU kernels against the torch code they replace, on the same inputs."""

import copy
import math
import os
import subprocess
import sys

import pytest
import torch

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.coverage import CoverageRaster
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.kernels import resolve_backend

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
        assert torch.equal(compiled.covered_grid(), reference.covered_grid())
        assert torch.equal(compiled.covered_cells, reference.covered_cells)
        torch.testing.assert_close(new, new_ref, rtol=0, atol=1e-7)
        assert torch.equal(seen, seen_ref)
        patch = compiled.known_around(centers, offsets)
        assert torch.equal(patch, reference.known_around(centers, offsets))
        shared += int((reference._map_cells() > 1).sum())  # claims, in the torch layout
    assert shared > 0  # the 1/k shares were exercised


def test_a_cell_on_the_circle_is_inside():
    """Radius and distances that are exact binary fractions put cell centers on the circle."""
    reference, compiled = twin_rasters(1, 256, 1 / 16, (0.0, 0.0, 1.0, 1.0))
    center = torch.tensor([[[100.5 / 256, 100.5 / 256 + 1 / 16]]])
    active = torch.ones(1, 1, dtype=torch.bool)
    assert torch.equal(
        compiled.stamp(center, active, 1 / 16)[0], reference.stamp(center, active, 1 / 16)[0]
    )
    assert torch.equal(compiled.covered_grid(), reference.covered_grid())


@pytest.mark.parametrize("stacked", [3, 200])
def test_stacked_claims_stay_exact(stacked):
    """Many discs claiming the same cells at once share them 1/k each, as in the torch stamp."""
    reference, compiled = twin_rasters(2, 32, 0.05, (0.0, 0.0, 1.0, 1.0))
    centers = torch.full((2, stacked, 2), 0.5)
    active = torch.ones(2, stacked, dtype=torch.bool)
    for discs in (centers, centers[:, :1] + 0.01):
        new, seen = compiled.stamp(discs, active[:, : discs.shape[1]], 0.05)
        new_ref, seen_ref = reference.stamp(discs, active[:, : discs.shape[1]], 0.05)
        torch.testing.assert_close(new, new_ref, rtol=0, atol=1e-9)
        assert torch.equal(seen, seen_ref)
        assert torch.equal(compiled.covered_grid(), reference.covered_grid())
        assert torch.equal(compiled.covered_cells, reference.covered_cells)
    assert int(reference._map_cells().max()) == stacked  # every disc claimed the center cell


def test_a_raster_moves_between_layouts_unchanged():
    reference, moved = twin_rasters(3, 97, 0.07, (-0.3, 0.2, 1.1, 1.9))
    gen = torch.Generator().manual_seed(5)
    centers = torch.rand(3, 6, 2, generator=gen) * 1.4 + torch.tensor([-0.3, 0.2])
    active = torch.rand(3, 6, generator=gen) < 0.8
    reference.stamp(centers, active, 0.07)
    moved.stamp(centers, active, 0.07)
    for backend in ("torch", "numba", "torch"):
        moved.set_backend(backend)
        assert moved.backend == backend
        assert torch.equal(moved.covered_grid(), reference.covered_grid())
        assert torch.equal(moved.covered_cells, reference.covered_cells)
        # Both layouts answer the next stamp alike.
        assert torch.equal(
            moved.seen_area(centers + 0.01, active, 0.05),
            reference.seen_area(centers + 0.01, active, 0.05),
        )


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e30])
def test_a_stray_center_never_writes_outside_the_raster(bad):
    raster = CoverageRaster(2, 64, backend="numba")
    centers = torch.tensor([[[bad, 0.5], [0.5, 0.5]], [[0.5, bad], [0.2, 0.2]]])
    active = torch.ones(2, 2, dtype=torch.bool)
    if math.isfinite(bad):
        raster.stamp(centers, active, 0.04)  # far off the map: covers nothing there
        alone = CoverageRaster(2, 64, backend="numba")
        alone.stamp(centers, torch.tensor([[False, True], [False, True]]), 0.04)
        assert torch.equal(raster.covered_grid(), alone.covered_grid())
    else:
        with pytest.raises(ValueError, match="finite"):
            raster.stamp(centers, active, 0.04)
    inactive = centers.clone()
    inactive[..., 0, :] = math.nan  # an empty slot's stale center is never looked at
    raster.stamp(inactive, active & torch.tensor([False, True]), 0.04)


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
        saved = env.pos, env.vel, env.trail
        trail_ref = torch.cat([env.trail[:, :, 1:], env.pos[:, :, None]], 2)
        contacts += int((env._contact_force().abs() > 1e-3).sum())
        wall, agents, obstacles = env._move_compiled(action)
        assert torch.equal(env.trail, trail_ref)
        pos, vel = env.pos, env.vel
        env.pos, env.vel, env.trail = saved  # the rollout goes on from the torch state
        wall_ref = env._integrate(force + env._contact_force())
        agents_ref, obstacles_ref = env._collisions()
        torch.testing.assert_close(pos, env.pos, rtol=0, atol=1e-6)
        torch.testing.assert_close(vel, env.vel, rtol=0, atol=1e-5)
        for hits, ref in ((wall, wall_ref), (agents, agents_ref), (obstacles, obstacles_ref)):
            assert torch.equal(hits, ref)
        env.backend = "torch"
        reference = env._observe()
        env.backend = "numba"
        env.raster.set_backend("numba")
        torch.testing.assert_close(env._observe(), reference, rtol=0, atol=1e-6)
        env.backend = "torch"
        env.raster.set_backend("torch")
    if config.contact_force > 0:
        assert contacts > 0  # the soft contact forces were exercised


def test_collision_counts_at_the_touching_distance_equal_torch():
    """The compiled counts skip the square root for pairs clearly apart; within a few float32
    steps of the touching distance they must still answer as ``_collisions`` does. Random
    offsets of up to 2e-6 relative give many distinct rounded distances on either side."""
    config = ExplorationConfig.explore4(contact_force=0.0)
    gen = torch.Generator().manual_seed(0)
    steps = torch.cat([(torch.rand(120, generator=gen) - 0.5) * 4e-6, torch.tensor([5e-5, 3e-4])])
    env = ExplorationEnv(config, num_envs=len(steps), seed=0)
    env.reset()
    agent_gap, obstacle_gap = 2 * config.body_radius, config.body_radius + config.obstacle_radius
    # Near the origin, where float32 positions are finest, so that the rounded distances
    # resolve the offsets.
    pos = torch.tensor([[0.045, 0.045], [0.0, 0.0], [0.045, 0.5], [0.5, 0.8]])
    pos = pos.repeat(len(steps), 1, 1)
    pos[:, 1] = pos[:, 0] + (agent_gap * (1 + steps))[:, None] * torch.tensor([0.6, 0.8])
    env.pos, env.vel = pos.clone(), torch.zeros_like(pos)
    env.active[:] = True
    env.obstacle_active[:] = False
    env.obstacle_active[:, 0] = True
    env.obstacles[:, 0] = pos[:, 2] + (obstacle_gap * (1 - steps))[:, None] * torch.tensor([1.0, 0])
    stay = torch.zeros(len(steps), env.n_agents, dtype=torch.int64)
    _, agent_hits, obstacle_hits = env._move_compiled(stay)
    assert torch.equal(env.pos, pos)  # nobody moved: the counts are at the set distances
    agent_ref, obstacle_ref = env._collisions()
    assert torch.equal(agent_hits, agent_ref) and torch.equal(obstacle_hits, obstacle_ref)
    for hits in (agent_ref[:, 0], obstacle_ref[:, 2]):  # both answers occur, many times
        assert 20 < int(hits.sum()) < len(steps) - 20


TWINS = {
    "explore16": ExplorationConfig.explore16(raster_resolution=128),
    "ties": ExplorationConfig.explore4(visual_range=2.0, observed_agents=6, observed_obstacles=9),
    "agents-overlap": ExplorationConfig.explore16(overlap_with="agents", raster_resolution=64),
    "short-trail": ExplorationConfig.explore4(trajectory_length=1, observed_agents=0),
    # Departures, an obstacle every 5 steps and continuous actions.
    "life-cycle": ExplorationConfig.explore16(
        lifetime=9, progress=1.0, action_type="continuous", raster_resolution=64
    ),
}


@pytest.mark.parametrize("config", TWINS.values(), ids=TWINS.keys())
def test_one_step_from_the_same_state_gives_the_same_outputs(config):
    """At every step of a torch rollout, a numba twin (a deep copy) takes the same step."""
    reference = ExplorationEnv(config, num_envs=8, seed=1, backend="torch")
    gen = torch.Generator().manual_seed(1)
    twin = ExplorationEnv(config, num_envs=8, seed=1, backend="numba")
    td = reference.reset()
    # At reset the corners are symmetric: equal distances, nearest-first ties.
    assert torch.equal(twin.reset()["agents", "observation"], td["agents", "observation"])
    departures = 0
    for _ in range(24):
        twin = copy.deepcopy(reference)
        twin.backend = "numba"
        twin.raster.set_backend("numba")
        if config.action_type == "discrete":
            action = torch.randint(0, config.n_actions, (8, reference.n_agents), generator=gen)
        else:
            action = torch.rand(8, reference.n_agents, 2, generator=gen) * 2 - 1
        td["agents", "action"] = action
        out, out_twin = reference.step(td.clone())["next"], twin.step(td.clone())["next"]
        assert torch.equal(twin.raster.covered_grid(), reference.raster.covered_grid())
        for key in ("collisions", "obstacle_collisions", ("agents", "mask")):
            assert torch.equal(out_twin[key], out[key]), key
        for key in ("id", "departed"):
            assert torch.equal(out_twin["agents", key], out["agents", key]), key
        for name in ("age", "step_count", "next_id", "obstacle_active", "path_active"):
            assert torch.equal(getattr(twin, name), getattr(reference, name)), name
        for name in ("obstacles", "path", "trail"):
            torch.testing.assert_close(getattr(twin, name), getattr(reference, name), msg=name)
        departures += int(out["agents", "departed"].sum())
        for key in (
            "exploration_rate",
            "new_area",
            ("agents", "reward"),
            ("agents", "observation"),
        ):
            torch.testing.assert_close(out_twin[key], out[key], rtol=0, atol=1e-5, msg=str(key))
        td = out
    assert (departures > 0) == (config.lifetime < 24)


def test_continuous_actions_may_carry_gradients():
    env = ExplorationEnv(ExplorationConfig.explore4(action_type="continuous"), num_envs=2, seed=0)
    policy = torch.nn.Linear(env.config.observation_dim, 2)

    def act(td):
        td["agents", "action"] = torch.tanh(policy(td["agents", "observation"]))
        return td

    assert env.backend == "numba"
    assert env.rollout(3, act)["next", "agents", "reward"].shape == (2, 3, 4, 1)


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


THREADS_PROBE = """
import torch
from mamecs.envs import ExplorationEnv, kernels
torch.set_num_threads(1)
if {numba_too}:
    kernels.set_threads(1)
env = ExplorationEnv(num_envs=4, n_agents_max=4, backend="numba")
env.rand_step(env.reset())
print(torch.get_num_threads())
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: nothing to undo")
@pytest.mark.parametrize("numba_too", [False, True])
def test_torch_thread_count_survives_the_first_kernel_launch(numba_too):
    """numba's OpenMP pool, started by the first kernel or set_num_threads, used to reset
    torch's thread count to one per core. A fresh process, since the pool starts once."""
    probe = THREADS_PROBE.format(numba_too=numba_too)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-1] == "1", out.stdout + out.stderr


@pytest.mark.parametrize("cutoff", [15.0, 104.0])
def test_contact_forces_vanish_past_the_cutoff_in_both_backends(cutoff):
    """MPE's softplus push stops ``contact_cutoff`` margins beyond touching: a pair just
    inside still pushes a body at rest (a tiny, nonzero velocity), one just beyond pushes it
    with exactly zero force, in the torch step and the compiled one alike. At 104 margins
    the cutoff lies where float32's exp underflows anyway: the untruncated model."""
    config = ExplorationConfig.explore4(contact_cutoff=cutoff)
    margins = torch.tensor([14.0, 14.9, 15.1, 16.0])  # beyond touching, per env
    env = ExplorationEnv(config, num_envs=len(margins), seed=0)
    env.reset()
    gap = 2 * config.body_radius + margins * config.contact_margin
    pos = torch.tensor([[0.2, 0.2], [0.0, 0.0], [0.8, 0.8], [0.8, 0.2]]).repeat(len(gap), 1, 1)
    pos[:, 1] = pos[:, 0] + gap[:, None] * torch.tensor([0.6, 0.8])
    env.pos, env.vel = pos.clone(), torch.zeros_like(pos)
    env.active[:] = True
    env.obstacle_active[:] = False
    pushed = margins < cutoff
    force = env._contact_force()
    assert torch.equal(force[:, :2].abs().sum((1, 2)) > 0, pushed)
    assert (force[:, 2:] == 0).all()
    env._move_compiled(torch.zeros(len(gap), env.n_agents, dtype=torch.int64))
    moving = env.vel[:, :2].abs().sum((1, 2)) > 0
    assert torch.equal(moving, pushed)
    env.vel = torch.zeros_like(pos)
    env.pos = pos.clone()
    env._integrate(force)
    assert torch.equal(env.vel[:, :2].abs().sum((1, 2)) > 0, pushed)
