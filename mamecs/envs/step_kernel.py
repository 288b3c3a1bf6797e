"""The whole compiled step: ``ExplorationEnv._advance`` and ``_observe`` in one pass per
environment (numba, CPU).

A step through the separate kernels of ``mamecs.envs.kernels`` leaves the life cycle, the
reward and the output to some forty whole-tensor torch ops between them, each a few
microseconds of dispatch and a pass over [B, N] tensors: together they took about as long
as the stamp. Here one kernel takes each environment through the step in the torch
step's order, with its state in cache:

    physics -> stamp -> reward and counters -> ages, departures, obstacle spawns,
    arrivals (and their stamps) -> path -> observation

The random numbers are drawn by the caller with the env's torch generator, in the torch
step's order and only on the steps where it draws them (``ExplorationEnv._advance``), so
both backends consume the same stream. Each part is the counterpart of torch code that
stays the reference: ``kernels`` pairs the physics, stamp and observation with theirs, and
``_score`` and ``_live`` follow ``ExplorationEnv._advance``, ``_spawn_obstacles``,
``_arrive``, ``_enter`` and ``_record_path`` operation by operation, in float32 where
those round in float32. ``tests/envs/test_kernels.py`` checks the whole step against the
torch backend's from the same state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from mamecs.envs.kernels import (
    STAMP_CHUNKS,
    _cover_discs,
    _move_env,
    _observe_env,
    _observe_scratch,
    _prefetch_discs,
    _prefetch_patches,
    _stamp_env,
    _stamp_scratch,
)


class Rules(NamedTuple):
    """The reward and the life cycle's constants (``ExplorationEnv._rules``); the float32
    ones are the torch step's scalars as it rounds them."""

    lifetime: int
    max_steps: int
    spawn_every: int  # the obstacle stage's m and n: n obstacles every m steps
    spawn_count: int
    arrival_every: int
    arrivals_per_wave: int
    spawn_gap2: np.float32  # a candidate this close (squared) to an agent or point is refused
    arrival_gap2: np.float32  # a point with a body this close (squared) is occupied
    cell_area: float
    disc_area: np.float32
    info_gain_scale: np.float32
    collision_reward: np.float32
    overlap_agents: bool  # S_inter against the other agents' discs, not the explored map
    radius: float  # the exploration radius
    # F(S_inter), as geometry.repeated_coverage_reward: rising + rising_slope * s below s2,
    # falling_curve * (s - s3)^2 + r3 above.
    r1: np.float32
    r3: np.float32
    s2: np.float32
    s3: np.float32
    rising_slope: np.float32
    falling_curve: np.float32


@njit(parallel=True, boundscheck=False, cache=True)
def step_envs(
    pos,
    vel,
    trail,
    active,
    age,
    agent_id,
    next_id,
    step_count,
    obstacles,
    obstacle_active,
    collisions,
    obstacle_collisions,
    path,
    path_active,
    bits,
    covered,
    actions,
    moves,
    action_force,
    candidates,
    keys,
    points,
    offsets,
    physics,
    rules,
    view,
    grid,
    obstacle_grid,
    scratch,
    claims,
    reward,
    info_gain,
    team_gain,
    departed,
    observation,
):
    """One step of every environment, in place on the state (``pos`` .. ``covered``, as
    ``ExplorationEnv`` holds it, the raster's ``bits`` [B, words] uint64 and ``covered``
    [B]); writes ``reward``, ``info_gain`` [B, N] float32, ``team_gain`` [B] float32,
    ``departed`` [B, N] bool and ``observation`` [B, N, D] float32.

    Inputs: the actions as ``kernels.advance_bodies`` takes them; ``candidates`` [B, c, t, 2]
    the obstacle spawns' candidate positions and ``keys`` [B, 4] the arrival points' shuffle
    keys, each with a first dimension of 0 on a step where no environment needs them;
    ``points`` [4, 2] the arrival points; ``offsets`` [P] the patch's. Constants:
    ``physics`` (``kernels.Physics``), ``rules`` (``Rules``), ``view`` (``kernels.View``),
    and the raster's ``grid`` for discs of the exploration radius and ``obstacle_grid`` for
    the obstacles' (``kernels.RasterGrid``). ``scratch`` and ``claims`` are the stamp's zero
    scratch (``kernels.stamp_discs``).
    """
    b, n = active.shape
    chunks = min(b, STAMP_CHUNKS)
    for chunk in prange(chunks):
        work = _stamp_scratch(chunk, scratch, claims, n, grid)
        looks = _observe_scratch(n, obstacles.shape[1], view, offsets.shape[0])
        force = np.empty((n, 2), np.float32)
        hits = np.empty((2, 3, n), np.float32)  # wall, agent, obstacle: this env's and the next's
        new_cells = np.empty(n)
        seen_cells = np.empty(n)
        spots = np.empty((max(rules.spawn_count, 4), 2), np.float32)  # discs covered unpaid
        obstacle_runs = np.empty((2, obstacle_grid.n_rows), np.int64)
        first, last = chunk * b // chunks, (chunk + 1) * b // chunks - 1
        # Each env's bodies move one env ahead of the rest of its step, so that the raster
        # lines under its new positions can be fetched while the env before is finished.
        # (One call site each: numba inlines a copy of the function per call site.)
        for ahead in range(first, last + 2):
            if ahead <= last:
                _move_env(
                    ahead,
                    pos,
                    vel,
                    trail,
                    active,
                    actions,
                    moves,
                    action_force,
                    obstacles,
                    obstacle_active,
                    physics,
                    hits[(ahead - first) % 2, 0],
                    hits[(ahead - first) % 2, 1],
                    hits[(ahead - first) % 2, 2],
                    force,
                )
                _prefetch_discs(bits[ahead], pos[ahead], active[ahead], grid)
                _prefetch_patches(bits[ahead], pos[ahead], active[ahead], offsets, view)
            if ahead == first:
                continue
            e = ahead - 1
            own = hits[(e - first) % 2]
            env = bits[e]
            covered[e] += _stamp_env(env, pos[e], active[e], grid, new_cells, seen_cells, work)
            _score(
                e,
                pos,
                active,
                own,
                new_cells,
                seen_cells,
                rules,
                collisions,
                obstacle_collisions,
                reward,
                info_gain,
                team_gain,
            )
            covered[e] += _live(
                e,
                pos,
                vel,
                trail,
                active,
                age,
                agent_id,
                next_id,
                step_count,
                obstacles,
                obstacle_active,
                path,
                path_active,
                env,
                candidates,
                keys,
                points,
                rules,
                grid,
                obstacle_grid,
                departed[e],
                spots,
                work.run_lo,
                work.run_hi,
                obstacle_runs,
            )
            _observe_env(
                e,
                pos,
                vel,
                age,
                step_count,
                trail,
                active,
                obstacles,
                obstacle_active,
                env,
                offsets,
                view,
                observation[e],
                looks,
            )


@njit(inline="always", boundscheck=False, cache=True)
def _lens_area(d, r):
    """The area two discs of radius r at distance d share (``geometry.lens_area``)."""
    if d >= 2.0 * r:
        return 0.0
    if d <= 0.0:
        return math.pi * r * r
    return 2.0 * r * r * math.acos(d / (2.0 * r)) - 0.5 * d * math.sqrt(4.0 * r * r - d * d)


@njit(boundscheck=False, cache=True)
def _score(
    e,
    pos,
    active,
    hits,
    new_cells,
    seen_cells,
    rules,
    collisions,
    obstacle_collisions,
    reward,
    info_gain,
    team_gain,
):
    """Environment ``e``'s rewards, info gains and team gain from its stamp's cell counts
    [N] and its hit counts ``hits`` [3, N] (wall, agent, obstacle), and its episode's
    collision counters, as ``ExplorationEnv._advance``."""
    f32, r = np.float32, rules
    wall_hit, agent_hits, obstacle_hits = hits[0], hits[1], hits[2]
    n = active.shape[1]
    gain = f32(0.0)
    agent_events, obstacle_events, wall_events = f32(0.0), f32(0.0), f32(0.0)
    for i in range(n):
        new_area = f32(new_cells[i] * r.cell_area)
        if r.overlap_agents:
            overlap = 0.0
            for j in range(n):
                if j != i and active[e, i] and active[e, j]:
                    dx, dy = pos[e, j, 0] - pos[e, i, 0], pos[e, j, 1] - pos[e, i, 1]
                    d = np.float64(f32(math.sqrt(np.float64(dx) * dx + np.float64(dy) * dy)))
                    overlap += _lens_area(d, r.radius)
            s = min(f32(overlap), r.s3)
        else:
            s = f32(seen_cells[i] * r.cell_area)
        s = min(max(s, f32(0.0)), r.s3)
        if s < r.s2:
            coverage = r.rising_slope * s + r.r1
        else:
            coverage = r.falling_curve * ((s - r.s3) * (s - r.s3)) + r.r3
        gained = new_area / r.disc_area
        hit = agent_hits[i] + obstacle_hits[i] + wall_hit[i]
        value = r.info_gain_scale * gained + r.collision_reward * hit + coverage
        reward[e, i] = value * f32(1.0 if active[e, i] else 0.0)
        info_gain[e, i] = gained
        gain += new_area
        agent_events += agent_hits[i]
        obstacle_events += obstacle_hits[i]
        wall_events += wall_hit[i]
    collisions[e] += agent_events / f32(2.0) + obstacle_events + wall_events
    obstacle_collisions[e] += obstacle_events
    team_gain[e] = gain


@njit(boundscheck=False, cache=True)
def _live(
    e,
    pos,
    vel,
    trail,
    active,
    age,
    agent_id,
    next_id,
    step_count,
    obstacles,
    obstacle_active,
    path,
    path_active,
    env,
    candidates,
    keys,
    points,
    rules,
    grid,
    obstacle_grid,
    departed,
    spots,
    run_lo,
    run_hi,
    obstacle_runs,
):
    """Environment ``e``'s life cycle after its stamp: ages and the step count, departures
    (into ``departed`` [N]), the obstacle spawn and the arrival wave when they are due, and
    the path's entry for this step. Returns the cells the new obstacles and the entering
    agents covered first (their discs are known map, credited to nobody)."""
    r = rules
    n = active.shape[1]
    for i in range(n):
        if active[e, i]:
            age[e, i] += 1
        departed[i] = active[e, i] and age[e, i] >= r.lifetime
        active[e, i] = active[e, i] and not departed[i]
    step_count[e] += 1
    step = step_count[e]
    ongoing = step < r.max_steps
    covered = 0
    if candidates.shape[0] > 0 and ongoing and step % r.spawn_every == 0:
        placed = _spawn(e, pos, active, obstacles, obstacle_active, candidates, points, r, spots)
        covered += _cover_discs(
            env, spots, placed, obstacle_grid, obstacle_runs[0], obstacle_runs[1]
        )
    if keys.shape[0] > 0 and ongoing and step % r.arrival_every == 0:
        entered = _arrive(
            e, pos, vel, trail, active, age, agent_id, next_id, departed, keys, points, r, spots
        )
        covered += _cover_discs(env, spots, entered, grid, run_lo, run_hi)
    t = min(step, r.max_steps)
    for i in range(n):
        path[e, t, i, 0], path[e, t, i, 1] = pos[e, i, 0], pos[e, i, 1]
        path_active[e, t, i] = active[e, i] or departed[i]
    return covered


@njit(inline="always", boundscheck=False, cache=True)
def _clear_of(x, y, bodies, present, points, gap2):
    """Whether (x, y) is at least sqrt(gap2) from every ``present`` body and every arrival
    point (squared float32 distances, as ``ExplorationEnv._spawn_obstacles``)."""
    for j in range(bodies.shape[0]):
        if present[j]:
            dx, dy = x - bodies[j, 0], y - bodies[j, 1]
            if not dx * dx + dy * dy >= gap2:
                return False
    for p in range(points.shape[0]):
        dx, dy = x - points[p, 0], y - points[p, 1]
        if not dx * dx + dy * dy >= gap2:
            return False
    return True


@njit(boundscheck=False, cache=True)
def _spawn(e, pos, active, obstacles, obstacle_active, candidates, points, rules, spots):
    """``ExplorationEnv._spawn_obstacles`` for environment ``e``: each new obstacle takes its
    first clear candidate, into the next free slot while there is one. Returns how many were
    placed, their positions in ``spots``."""
    capacity = obstacle_active.shape[1]
    n_now = 0
    for j in range(capacity):
        n_now += obstacle_active[e, j]
    found = 0
    placed = 0
    for c in range(candidates.shape[1]):
        for t in range(candidates.shape[2]):
            x, y = candidates[e, c, t, 0], candidates[e, c, t, 1]
            if _clear_of(x, y, pos[e], active[e], points, rules.spawn_gap2):
                slot = n_now + found
                found += 1
                if slot < capacity:
                    obstacles[e, slot, 0], obstacles[e, slot, 1] = x, y
                    obstacle_active[e, slot] = True
                    spots[placed, 0], spots[placed, 1] = x, y
                    placed += 1
                break
    return placed


@njit(boundscheck=False, cache=True)
def _arrive(
    e, pos, vel, trail, active, age, agent_id, next_id, departed, keys, points, rules, spots
):
    """``ExplorationEnv._arrive`` and ``_enter`` for environment ``e``: up to
    ``arrivals_per_wave`` agents enter the first free slots (not freed this step) at the free
    arrival points, in the order of the shuffled keys. Returns how many entered, their
    positions in ``spots``."""
    f32 = np.float32
    n, n_points = active.shape[1], points.shape[0]
    # A point's key + 2 if occupied: free points first, each group shuffled.
    order = np.empty(n_points, np.int64)
    rank_key = np.empty(n_points, np.float32)
    free_points = 0
    for p in range(n_points):
        occupied = False
        for i in range(n):
            if active[e, i]:
                dx, dy = pos[e, i, 0] - points[p, 0], pos[e, i, 1] - points[p, 1]
                occupied |= dx * dx + dy * dy < rules.arrival_gap2
        free_points += not occupied
        key = keys[e, p] + (f32(2.0) if occupied else f32(0.0))
        at = p  # a stable insertion sort: equal keys keep their point order
        while at > 0 and rank_key[at - 1] > key:
            rank_key[at], order[at] = rank_key[at - 1], order[at - 1]
            at -= 1
        rank_key[at], order[at] = key, p
    room = min(free_points, rules.arrivals_per_wave)
    entered = 0
    for i in range(n):
        if entered == room:
            break
        if active[e, i] or departed[i]:
            continue
        point = order[min(entered, n_points - 1)]
        x, y = points[point, 0], points[point, 1]
        pos[e, i, 0], pos[e, i, 1] = x, y
        vel[e, i, 0], vel[e, i, 1] = 0.0, 0.0
        for t in range(trail.shape[2]):
            trail[e, i, t, 0], trail[e, i, t, 1] = x, y
        age[e, i] = 0
        agent_id[e, i] = next_id[e] + entered
        active[e, i] = True
        spots[entered, 0], spots[entered, 1] = x, y
        entered += 1
    next_id[e] += entered
    return entered
