import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mamecs.envs.coverage import DEFAULT_RESOLUTION, CoverageRaster
from mamecs.envs.geometry import union_area

R = 0.04


def brute_force_disc(raster: CoverageRaster, center, radius) -> torch.Tensor:
    """Every cell whose center lies in the disc, tested cell by cell over the whole grid."""
    g = raster.resolution
    xs = (torch.arange(g, dtype=torch.float64) + 0.5) * raster.cell_width + raster.box[0]
    ys = (torch.arange(g, dtype=torch.float64) + 0.5) * raster.cell_height + raster.box[1]
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return (xx - center[0]) ** 2 + (yy - center[1]) ** 2 <= radius**2


def random_walks(n_agents: int, steps: int, seed: int) -> torch.Tensor:
    """Trajectories [T, N, 2] that move 1.5 r a step, as the simulator's agents can."""
    gen = torch.Generator().manual_seed(seed)
    pos = torch.rand(n_agents, 2, generator=gen, dtype=torch.float64) * 0.9 + 0.05
    out = [pos]
    for _ in range(steps - 1):
        angle = torch.rand(n_agents, generator=gen, dtype=torch.float64) * 2 * math.pi
        pos = (pos + 1.5 * R * torch.stack([angle.cos(), angle.sin()], -1)).clamp(0, 1)
        out.append(pos)
    return torch.stack(out).float()


@given(
    st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.005, 0.05), st.sampled_from([17, 64, 100])
)
def test_stamped_cells_are_exactly_the_cells_whose_center_is_inside(x, y, radius, g):
    raster = CoverageRaster(1, g, max_radius=0.05)
    centers = torch.tensor([[[x, y]]], dtype=torch.float64)
    new, seen = raster.stamp(centers, torch.ones(1, 1, dtype=torch.bool), radius)
    expected = brute_force_disc(raster, (x, y), radius)
    assert torch.equal(raster.covered_grid(0), expected)
    assert raster.covered_cells.item() == expected.sum().item()
    assert new.item() == pytest.approx(expected.sum().item() * raster.cell_area)
    assert seen.item() == 0.0


def test_second_visit_is_seen_not_new():
    raster = CoverageRaster(1)
    centers = torch.tensor([[[0.5, 0.5]]])
    active = torch.ones(1, 1, dtype=torch.bool)
    first, _ = raster.stamp(centers, active, R)
    assert first.item() == pytest.approx(math.pi * R * R, rel=0.02)
    assert raster.seen_area(centers, active, R).item() == pytest.approx(first.item())
    again, seen = raster.stamp(centers, active, R)
    assert again.item() == 0.0 and seen.item() == pytest.approx(first.item())


def test_shared_new_cells_are_split_so_gains_sum_to_the_team_gain():
    raster = CoverageRaster(2)
    centers = torch.tensor(
        [[[0.5, 0.5], [0.5, 0.5], [0.53, 0.5]], [[0.2, 0.2], [0.8, 0.8], [0.21, 0.2]]]
    )
    active = torch.ones(2, 3, dtype=torch.bool)
    new, _ = raster.stamp(centers, active, R)
    assert new[0, 0].item() == pytest.approx(new[0, 1].item())  # the same disc twice: halves
    assert torch.allclose(new.sum(1), raster.covered_area, rtol=1e-6)
    step = raster.covered_area.clone()
    new, _ = raster.stamp(centers + 0.03, active, R)
    assert torch.allclose(new.sum(1), raster.covered_area - step, rtol=1e-5, atol=1e-9)


@given(st.integers(2, 5), st.floats(0.1, 0.9), st.floats(0.1, 0.9), st.floats(0.0, 0.07))
def test_k_discs_claiming_a_cell_share_it_exactly(k, x, y, gap):
    """k copies of a disc and a neighbour at ``gap``: copies split their cells k ways, the
    cells also in the neighbour k + 1 ways, and the gains add up to the covered growth."""
    raster = CoverageRaster(1, 64)
    centers = torch.tensor([[[x, y]] * k + [[x + gap, y]]], dtype=torch.float64)
    new, _ = raster.stamp(centers, torch.ones(1, k + 1, dtype=torch.bool), R)
    own = brute_force_disc(raster, (x, y), R)
    other = brute_force_disc(raster, (x + gap, y), R)
    cell = raster.cell_area
    expected = ((own & ~other).sum() / k + (own & other).sum() / (k + 1)).item() * cell
    assert torch.allclose(new[0, :k], torch.full((k,), expected, dtype=torch.float64))
    assert new.sum().item() == pytest.approx(raster.covered_area.item(), rel=1e-6)
    assert raster.covered_cells.item() == (own | other).sum().item()


def test_a_stray_disc_covers_only_map_cells_and_far_ones_nothing():
    raster = CoverageRaster(1, 64)
    far = torch.tensor([[[-3.0, 0.5], [0.5, 7.0], [1.02, 0.5]]])
    new, seen = raster.stamp(far, torch.ones(1, 3, dtype=torch.bool), R)
    edge = brute_force_disc(raster, (1.02, 0.5), R)
    assert new[0, :2].tolist() == [0.0, 0.0] and seen.sum().item() == 0.0
    assert torch.equal(raster.covered_grid(0), edge) and edge.any()


@given(st.floats(-0.1, 1.1), st.floats(-0.1, 1.1))
def test_known_around_reads_the_cell_under_each_grid_point(x, y):
    raster = CoverageRaster(1, 32)
    raster.stamp(torch.tensor([[[0.4, 0.6], [0.7, 0.2]]]), torch.ones(1, 2, dtype=torch.bool), R)
    offsets = torch.linspace(-0.2, 0.2, 9)
    known = raster.known_around(torch.tensor([[[x, y]]]), offsets)[0, 0]
    grid = raster.covered_grid(0)
    # The points in float32, as the raster sees them; a cell is 1/32 wide.
    xs = ((torch.tensor(x, dtype=torch.float32) + offsets) * 32).floor().long().tolist()
    ys = ((torch.tensor(y, dtype=torch.float32) + offsets) * 32).floor().long().tolist()
    for i, row in enumerate(ys):
        for j, col in enumerate(xs):
            outside = not (0 <= col < 32 and 0 <= row < 32)
            assert known[i, j].item() == (outside or grid[row, col].item())


def test_inactive_discs_cover_nothing_and_gain_nothing():
    raster = CoverageRaster(1)
    centers = torch.tensor([[[0.3, 0.3], [0.7, 0.7]]])
    active = torch.tensor([[True, False]])
    new, seen = raster.stamp(centers, active, R)
    assert new[0, 1].item() == 0.0 and seen[0, 1].item() == 0.0
    assert (
        raster.seen_area(torch.tensor([[[0.7, 0.7]]]), torch.ones(1, 1, dtype=torch.bool), R) == 0
    )


def test_cells_beyond_the_walls_never_count():
    raster = CoverageRaster(1)
    new, _ = raster.stamp(torch.tensor([[[0.0, 0.0]]]), torch.ones(1, 1, dtype=torch.bool), R)
    assert new.item() == pytest.approx(math.pi * R * R / 4, rel=0.05)
    assert raster.exploration_rate.item() == pytest.approx(math.pi * R * R / 4, rel=0.05)


def test_environments_are_independent_and_partial_reset_clears_only_its_own():
    batched = CoverageRaster(3, 64)
    alone = [CoverageRaster(1, 64) for _ in range(3)]
    walks = torch.stack([random_walks(4, 10, seed) for seed in range(3)], 1)  # [T, B, N, 2]
    active = torch.ones(3, 4, dtype=torch.bool)
    for t in range(walks.shape[0]):
        new, seen = batched.stamp(walks[t], active, R)
        for b, raster in enumerate(alone):
            new_b, seen_b = raster.stamp(walks[t, b : b + 1], active[b : b + 1], R)
            assert torch.equal(new[b : b + 1], new_b) and torch.equal(seen[b : b + 1], seen_b)
    kept = batched.covered_grid()
    batched.reset(torch.tensor([False, True, False]))
    assert batched.covered_cells[1] == 0 and not batched.covered_grid(1).any()
    assert torch.equal(batched.covered_grid()[[0, 2]], kept[[0, 2]])
    assert torch.equal(
        batched.covered_cells[[0, 2]], torch.stack([r.covered_cells[0] for r in alone])[[0, 2]]
    )


def test_running_count_matches_the_grid():
    raster = CoverageRaster(2, 128)
    walks = torch.stack([random_walks(16, 30, seed) for seed in (5, 6)], 1)
    active = torch.ones(2, 16, dtype=torch.bool)
    for t in range(walks.shape[0]):
        raster.stamp(walks[t], active, R)
    for b in range(2):
        assert raster.covered_cells[b].item() == raster.covered_grid(b).sum().item()


@pytest.mark.parametrize("seed", range(4))
def test_exploration_rate_within_a_tenth_of_a_point_of_the_exact_union(seed):
    walks = random_walks(16, 60, seed)  # 960 discs
    raster = CoverageRaster(1, DEFAULT_RESOLUTION)
    active = torch.ones(1, 16, dtype=torch.bool)
    for t in range(walks.shape[0]):
        raster.stamp(walks[t][None], active, R)
    exact = union_area(walks.reshape(-1, 2).double().numpy(), R)
    assert abs(raster.exploration_rate.item() - exact) * 100 <= 0.1


def test_bad_input():
    with pytest.raises(ValueError, match="num_envs"):
        CoverageRaster(0)
    with pytest.raises(ValueError, match="resolution"):
        CoverageRaster(1, 1)
    with pytest.raises(ValueError, match="box"):
        CoverageRaster(1, box=(0, 0, 0, 1))
    with pytest.raises(ValueError, match="max_radius=0.5 spans"):
        CoverageRaster(1, 1024, max_radius=0.5)
    raster = CoverageRaster(1, max_radius=0.05)
    active = torch.ones(1, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="radius"):
        raster.stamp(torch.zeros(1, 1, 2), active, 0.06)
    with pytest.raises(ValueError, match="centers"):
        raster.stamp(torch.zeros(1, 2), active, 0.04)
    with pytest.raises(ValueError, match=r"centers must have shape \[1, N, 2\]"):
        raster.stamp(torch.zeros(2, 1, 2), torch.ones(2, 1, dtype=torch.bool), 0.04)


def test_raster_area_of_one_disc_converges_with_resolution():
    errors = []
    for g in (64, 256, 1024):
        raster = CoverageRaster(1, g)
        new, _ = raster.stamp(
            torch.tensor([[[0.4123, 0.5871]]], dtype=torch.float64),
            torch.ones(1, 1, dtype=torch.bool),
            R,
        )
        errors.append(abs(new.item() - math.pi * R * R))
    assert errors[2] < errors[0]
    assert np.all(np.array(errors) / (math.pi * R * R) < 0.05)
