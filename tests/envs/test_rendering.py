"""Frames of ``ExplorationEnv`` (``mamecs.envs.rendering``) and the episode recorder."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.rendering import (
    EXPLORED_RGB,
    UNEXPLORED_RGB,
    pixel_of,
    render_state,
    trajectory_segments,
)

PRESETS = {"explore4": ExplorationConfig.explore4, "explore16": ExplorationConfig.explore16}
EXPLORED = np.round(np.array(EXPLORED_RGB) * 255).astype(np.uint8)
UNEXPLORED = np.round(np.array(UNEXPLORED_RGB) * 255).astype(np.uint8)


def make_env(preset: str = "explore16", num_envs: int = 1, seed: int = 0) -> ExplorationEnv:
    env = ExplorationEnv(PRESETS[preset](), num_envs=num_envs, seed=seed)
    env.reset()
    return env


def random_steps(env: ExplorationEnv, steps: int, seed: int = 0) -> None:
    generator = torch.Generator().manual_seed(seed)
    shape = (env.num_envs, env.n_agents)
    for _ in range(steps):
        action = torch.randint(env.config.n_actions, shape, generator=generator)
        env.step(env.full_action_spec.zero().set(("agents", "action"), action))


def is_clear(env: ExplorationEnv, point: tuple[float, float]) -> bool:
    """Whether (x, y) is farther than 0.1 from every agent, obstacle and path point (env 0)."""
    things = torch.cat(
        [
            env.pos[0][env.active[0]],
            env.obstacles[0][env.obstacle_active[0]],
            env.path[0][env.path_active[0]],
        ]
    )
    return bool((things - torch.tensor(point)).norm(dim=-1).min() > 0.1)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_frame_shape_dtype_fresh_and_stepped(preset: str) -> None:
    env = make_env(preset)
    frame = env.render()  # the env's own entry point: 512 pixels by default
    assert frame.shape == (512, 512, 3) and frame.dtype == np.uint8
    random_steps(env, 5)
    for size in (96, 257):
        frame = render_state(env, 0, size=size)
        assert frame.shape == (size, size, 3) and frame.dtype == np.uint8
        assert frame.flags.c_contiguous


def test_frame_changes_during_an_episode() -> None:
    env = make_env("explore16", seed=1)
    first = render_state(env, size=192)
    random_steps(env, 20, seed=1)
    later = render_state(env, size=192)
    # Agents moved, arrived and explored: a large part of the picture is different.
    changed = (first != later).any(-1).mean()
    assert changed > 0.05, changed


def test_explored_cells_are_drawn_where_they_are() -> None:
    """A disc stamped into the raster shows in the explored colour at its place, y up."""
    env = make_env("explore4", seed=2)
    size = 256
    # Pairs mirrored in y, so an image drawn upside down would fail.
    candidates = [(x, y) for x in (0.3, 0.45, 0.6) for y in (0.7, 0.62, 0.78)]
    pairs = [(x, y) for x, y in candidates if is_clear(env, (x, y)) and is_clear(env, (x, 1 - y))]
    assert pairs, "this seed left no clear pair of test points"
    point = pairs[0]
    x, y = point
    before = render_state(env, size=size)
    assert (before[pixel_of((x, y), size)] == UNEXPLORED).all()
    env.raster.stamp(
        torch.tensor([[[x, y]]]), torch.tensor([[True]]), env.config.exploration_radius
    )
    after = render_state(env, size=size)
    assert (after[pixel_of((x, y), size)] == EXPLORED).all()
    assert (after[pixel_of((x, 1.0 - y), size)] == UNEXPLORED).all()  # its mirror image
    assert (after[pixel_of((x + 0.1, y), size)] == UNEXPLORED).all()  # outside the disc


def segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance from each point [M, 2] to the nearest of the segments [K, 2, 2], [M]."""
    a, b = segments[None, :, 0], segments[None, :, 1]
    ab = b - a
    t = ((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)
    nearest = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(points[:, None] - nearest, axis=-1).min(1)


def test_explored_pixels_match_the_raster_after_a_rollout() -> None:
    """Where no artist is drawn, a pixel has the explored colour iff its cell is covered."""
    env = make_env("explore16", seed=3)
    random_steps(env, 20, seed=3)
    cfg, size = env.config, 256
    frame = render_state(env, size=size)
    grid = env.raster.covered_grid(0).numpy()
    g = grid.shape[0]
    axis = np.linspace(0.02, 0.98, 49)
    points = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    # Keep the points clear of every drawn artist: agents with their exploration outline,
    # obstacles and trajectory lines.
    agents = env.pos[0][env.active[0]].numpy()
    obstacles = env.obstacles[0][env.obstacle_active[0]].numpy()
    t = int(env.step_count[0])
    segments, _ = trajectory_segments(
        env.path[0, : t + 1].numpy(), env.path_active[0, : t + 1].numpy(), 0.06
    )
    clear = (
        (np.linalg.norm(points[:, None] - agents, axis=-1).min(1) > cfg.exploration_radius + 0.01)
        & (np.linalg.norm(points[:, None] - obstacles, axis=-1).min(1) > cfg.obstacle_radius + 0.01)
        & (segment_distance(points, segments) > 0.012)
    )
    seen = {True: 0, False: 0}
    for x, y in points[clear]:
        row, col = int(y * g), int(x * g)
        explored = bool(grid[row, col])
        # Skip points near the edge of the explored area, where the pixel may show the next cell.
        near = grid[max(row - 2, 0) : row + 3, max(col - 2, 0) : col + 3]
        if bool(near.all()) != explored or bool(near.any()) != explored:
            continue
        expected = EXPLORED if explored else UNEXPLORED
        assert (frame[pixel_of((x, y), size)] == expected).all(), (x, y, explored)
        seen[explored] += 1
    assert seen[True] > 20 and seen[False] > 20, seen


def test_env_index_is_validated() -> None:
    env = make_env("explore4", num_envs=2)
    assert render_state(env, 1, size=64).shape == (64, 64, 3)
    for bad in (2, -1):
        with pytest.raises(IndexError, match="env_index"):
            render_state(env, bad, size=64)
    with pytest.raises(IndexError, match="env_index"):
        env.render(5)


def test_trajectory_breaks_at_gaps_and_at_a_new_agent() -> None:
    # One slot: steps 0-1 moving, step 2 empty, steps 3-4 moving, then a jump at step 5 (a new
    # agent entering the slot in the step its predecessor left).
    xs = np.array([0.10, 0.12, 0.0, 0.50, 0.52, 0.90, 0.91])
    path = np.stack([xs, np.full_like(xs, 0.5)], -1)[:, None]  # [T, 1, 2]
    active = np.array([1, 1, 0, 1, 1, 1, 1], dtype=bool)[:, None]
    segments, slots = trajectory_segments(path, active, max_step=0.06)
    starts = segments[:, 0, 0].round(2).tolist()
    assert starts == [0.10, 0.50, 0.90] and slots.tolist() == [0, 0, 0]


def test_record_episode_writes_every_frame(tmp_path: Path, recorder) -> None:
    output = tmp_path / "nested" / "episode.gif"
    argv = ["--preset", "explore4", "--seed", "1", "--size", "96", "--fps", "10"]
    written = recorder.main([*argv, "--output", str(output)])
    assert written == output and output.exists()
    with Image.open(output) as gif:
        assert gif.n_frames == ExplorationConfig().max_steps + 1  # reset frame + one per step
        assert gif.size == (96, 96)


def test_record_episode_mp4_needs_ffmpeg(tmp_path: Path, recorder) -> None:
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        pytest.skip("imageio-ffmpeg is installed: MP4 is supported")
    with pytest.raises(RuntimeError, match=r"\.gif"):
        recorder.main(["--size", "32", "--output", str(tmp_path / "episode.mp4")])
