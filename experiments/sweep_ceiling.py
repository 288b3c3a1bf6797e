"""How much of the explore4 map a hand-planned sweep covers in one episode: a reachable rate.

    python experiments/sweep_ceiling.py                 # obstacle-free map, a small grid
    python experiments/sweep_ceiling.py --obstacles     # the preset's obstacles (no avoidance)

Issue #4 asks the learner for a greedy exploration rate of 0.90 on explore4, where the greedy
frontier baseline reaches about 0.74 and the learner plateaus about there. This script asks what
the dynamics allow: each of the four agents, starting at its corner, sweeps its quadrant of the
map in lanes ``--lane-scale`` disc diameters apart (a boustrophedon), steering with the discrete
moves, always at full speed: every step it takes the move whose next velocity (damping, force,
speed cap, as the env integrates it) comes closest to heading for its next waypoint, and takes
the next waypoint once within ``--reach`` of this one. No learning and no coordination beyond
the fixed split, and no obstacle avoidance: with ``--obstacles`` agents run into obstacles and
stay pinned there, so that number is a lower bound for the map with obstacles.

The table gives, per (lane scale, reach), the end-of-episode exploration rate (mean ± std over
episodes; without obstacles every episode is the same) and obstacle collisions. Only explore4
(four agents entering at the four corners at step 0) is supported.
"""

from __future__ import annotations

import argparse
import itertools

import torch

from mamecs.envs.config import DISCRETE_DIRECTIONS, ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv


def lane_waypoints(config: ExplorationConfig, lane_scale: float) -> torch.Tensor:
    """A quadrant's boustrophedon [P, 2], in the frame of its corner (axes pointing inward)."""
    if not lane_scale > 0:
        raise ValueError(f"lane_scale must be > 0, got {lane_scale!r}")
    r, half = config.exploration_radius, config.map_size / 2
    spacing = 2 * r * lane_scale
    points, y, lane = [], r, 0
    while y <= half + 1e-9:
        near, far = r, half - r / 2
        ends = (near, far) if lane % 2 == 0 else (far, near)
        points += [(ends[0], y), (ends[1], y)]
        y, lane = y + spacing, lane + 1
    return torch.tensor(points)


def sweep_episode(
    config: ExplorationConfig, num_envs: int, lane_scale: float, reach: float, seed: int
) -> dict[str, torch.Tensor]:
    """One episode of the sweep in ``num_envs`` envs; the end-of-episode metrics [B]."""
    if not reach > 0:
        raise ValueError(f"reach must be > 0, got {reach!r}")
    env = ExplorationEnv(config, num_envs=num_envs, seed=seed)
    td = env.reset()
    corner = env.pos > config.map_size / 2  # [B, N, 2]: which corner each agent entered at
    sign = torch.where(corner, -1.0, 1.0)
    origin = torch.where(corner, config.map_size, 0.0)
    route = origin[:, :, None] + sign[:, :, None] * lane_waypoints(config, lane_scale)
    last = route.shape[2] - 1
    moves = torch.tensor(DISCRETE_DIRECTIONS) * config.force_scale / config.mass * config.dt
    target = torch.zeros(num_envs, env.n_agents, dtype=torch.int64)

    def goal() -> torch.Tensor:
        index = target.clamp(max=last)[..., None, None].expand(-1, -1, 1, 2)
        return route.gather(2, index).squeeze(2)

    for _ in range(config.max_steps):
        target += ((goal() - env.pos).norm(dim=-1) < reach).long()
        heading = goal() - env.pos
        want = heading / heading.norm(dim=-1, keepdim=True).clamp(min=1e-6) * config.max_speed
        after = env.vel[:, :, None] * (1 - config.damping) + moves  # [B, N, |A|, 2]
        speed = after.norm(dim=-1, keepdim=True)
        after = after * (config.max_speed / speed.clamp(min=config.max_speed))
        td["agents", "action"] = (after - want[:, :, None]).norm(dim=-1).argmin(-1)
        td = env.step(td)["next"]
    return {key: td[key] for key in ("exploration_rate", "obstacle_collisions")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--obstacles", action="store_true", help="keep the preset's obstacles")
    parser.add_argument("--lane-scale", type=float, nargs="+", default=[0.9, 1.0, 1.2])
    parser.add_argument("--reach", type=float, nargs="+", default=[0.03, 0.04, 0.06])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    overrides = {} if args.obstacles else {"n_obstacles_initial": 0, "obstacle_schedule": ((1, 0),)}
    config = ExplorationConfig.explore4(**overrides)
    print(f"explore4, {'with' if args.obstacles else 'without'} obstacles, {args.num_envs} envs")
    print("| lane scale | reach | exploration rate | obstacle collisions |")
    print("|---|---|---|---|")
    for lane_scale, reach in itertools.product(args.lane_scale, args.reach):
        metrics = sweep_episode(config, args.num_envs, lane_scale, reach, args.seed)
        rate, hits = metrics["exploration_rate"], metrics["obstacle_collisions"]
        print(
            f"| {lane_scale:.2f} | {reach:.2f} | {rate.mean():.3f} ± {rate.std(correction=0):.3f} "
            f"| {hits.mean():.1f} |"
        )


if __name__ == "__main__":
    main()
