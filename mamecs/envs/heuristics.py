"""Scripted baselines for ``ExplorationEnv``: a random policy and a greedy frontier explorer.

Both are callables on a TensorDict, like a TorchRL policy, so ``env.rollout(60, policy)``
works, and both are batched over environments [B] and agent slots [N] with no Python loop
over either. ``FrontierPolicy`` is simulator-aware: it reads the state (positions,
velocities, obstacles and the coverage raster) from the env it was built with rather than
from the observations, which makes it a reference for learned policies, not a competitor
under the same information.

``run_episodes`` rolls a policy out for a number of episodes and returns the end-of-episode
metrics that ``experiments/baselines.py`` tabulates.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from mamecs.envs.exploration import ExplorationEnv

ACTION_KEY = ("agents", "action")
SUCCESS_EXPLORATION_RATE = 0.9  # success: no obstacle collision and at least this rate at the end
METRICS = ("exploration_rate", "collisions", "obstacle_collisions", "reward", "success")


def _make_generator(device: torch.device, seed: int | None) -> torch.Generator:
    generator = torch.Generator(device=device)
    if seed is None:
        seed = int(torch.empty((), dtype=torch.int64).random_().item())
    generator.manual_seed(int(seed))
    return generator


class RandomPolicy:
    """Uniformly random actions for every agent slot (the env ignores the inactive ones).

    Discrete: int64 [B, N] uniform in 0..4. Continuous: float [B, N, 2] uniform in [-1, 1].

    Args:
        env: the env whose action space (and device) to sample.
        seed: seeds the policy's own generator, so its draws never disturb the env's.
    """

    def __init__(self, env: ExplorationEnv, seed: int | None = None) -> None:
        self.env = env
        self.generator = _make_generator(env.device, seed)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        env, cfg = self.env, self.env.config
        shape = (env.num_envs, env.n_agents)
        if cfg.action_type == "discrete":
            action = torch.randint(
                0, cfg.n_actions, shape, generator=self.generator, device=env.device
            )
        else:
            unit = torch.rand(*shape, 2, generator=self.generator, device=env.device)
            action = unit * 2.0 - 1.0
        tensordict.set(ACTION_KEY, action)
        return tensordict


class FrontierPolicy:
    """Greedy frontier exploration: auctioned targets, then a short safe coverage plan.

    Each step, for every agent of every env at once:

    1. **Frontier.** The env's coverage raster is average-pooled to a ``coarse`` x ``coarse``
       grid; a coarse cell is a target while less than ``explored_fraction`` of it is covered.
       Target points are the cell centers, pulled in from the walls to where a body fits.
    2. **Auction** (``auction_rounds`` vectorised rounds). Every agent without a target bids
       on its cheapest open one (distance, times ``1 + heading_weight * (1 - cos)`` of the
       angle to its motion, so it keeps going rather than turning back); the cheapest bidder
       on each target wins it, the targets within ``claim_radius`` of a won one close, and the
       losers bid on their next-cheapest next round. Whoever is left after the last round
       takes its cheapest target even if it is held.
    3. **Steering.** A desired velocity at full speed toward the target, plus repulsion from
       the teammates within ``margin`` body radii of contact; walls and obstacles cap the
       speed of approach within ``barrier_margin`` body radii and turn the excess sideways,
       so an agent slides along a wall or around an obstacle instead of stalling.
    4. **Plan.** Every sequence of ``horizon`` actions (a first candidate, then the 5
       discrete forces) is rolled out with the env's own physics (damping, force, speed cap)
       and scored: distance of its end from the carrot (where the desired velocity would
       take the agent in ``horizon`` steps) minus ``gain_weight`` times the uncovered area
       its discs would see (``gain_map``), plus ``safety_penalty`` times how deep it would
       come into contact with a wall, one of the ``nearest`` obstacles (both x100: their
       positions are known) or teammates (where they would coast; with ``replan``, also
       along their own best plans, then every agent picks again), counting at the end the
       distance it still needs to brake. The agent takes the best sequence's first action.

    Discrete candidates are the 5 actions. Continuous ones are the force that reaches the
    desired velocity exactly, zero, and the 8 compass directions; the action is that force.

    Why a plan rather than the action nearest the desired direction: with the default
    physics, the smallest discrete step from rest (0.05) is wider than the gap a sweep along
    a wall leaves, so an agent must start braking steps ahead; and the local gain is what
    makes the sweeps hug walls and obstacles and fill the holes the coarse grid misses.

    Args:
        env: the env to read the state from and act in.
        coarse: cells per side of the target grid.
        explored_fraction: a coarse cell stops being a target once this fraction is covered.
        auction_rounds: rounds of the target auction.
        claim_radius: targets this close (map units) to a won one are closed to the others;
            None: the exploration diameter, so two agents do not sweep one swath.
        heading_weight: how much dearer a target behind an agent is than one ahead.
        margin: teammates repel within this many body radii of contact.
        barrier_margin: walls and obstacles slow the approach within this many body radii.
        repulsion: strength of the teammates' repulsion, in max speeds.
        safety_penalty: score per unit of predicted contact depth with a teammate.
        horizon: actions per planned sequence (5**horizon sequences for discrete actions).
        nearest: obstacles and teammates considered by each agent's plan.
        gain_weight: score per disc-area of uncovered map the plan's discs would see.
        gain_resolution: cells per side of the gain map.
        replan: plan a second time against the teammates' first plans.
    """

    def __init__(
        self,
        env: ExplorationEnv,
        coarse: int = 16,
        explored_fraction: float = 0.5,
        auction_rounds: int = 4,
        claim_radius: float | None = None,
        heading_weight: float = 1.0,
        margin: float = 2.5,
        barrier_margin: float = 3.0,
        repulsion: float = 1.0,
        safety_penalty: float = 1e5,
        horizon: int = 3,
        nearest: int = 4,
        gain_weight: float = 100.0,
        gain_resolution: int = 64,
        replan: bool = True,
    ) -> None:
        cfg, dev = env.config, env.device
        for key, value in (("coarse", coarse), ("horizon", horizon), ("nearest", nearest)):
            if int(value) < 1:
                raise ValueError(f"{key} must be >= 1, got {value!r}")
        self.env = env
        self.coarse = int(coarse)
        self.explored_fraction = float(explored_fraction)
        self.auction_rounds = int(auction_rounds)
        self.claim_radius = 2 * cfg.exploration_radius if claim_radius is None else claim_radius
        self.heading_weight = float(heading_weight)
        self.margin = float(margin) * cfg.body_radius
        self.barrier_margin = float(barrier_margin) * cfg.body_radius
        self.repulsion = float(repulsion)
        self.safety_penalty = float(safety_penalty)
        self.horizon = int(horizon)
        self.nearest = int(nearest)
        self.gain_weight = float(gain_weight)
        self.gain_resolution = int(gain_resolution)
        self.replan = bool(replan)

        # Target points [T, 2]: coarse cell centers, flat index row * C + col (row = y,
        # col = x), pulled in from the walls so that reaching one never touches a wall.
        side = cfg.map_size / self.coarse
        centers = (torch.arange(self.coarse, device=dev, dtype=torch.float32) + 0.5) * side
        gy, gx = torch.meshgrid(centers, centers, indexing="ij")
        self._inset = cfg.body_radius + 0.3 * cfg.exploration_radius
        self.targets = torch.stack([gx.flatten(), gy.flatten()], -1).clamp(
            self._inset, cfg.map_size - self._inset
        )
        self._target_gap = torch.cdist(self.targets, self.targets)  # [T, T]
        angles = torch.arange(8, device=dev) * (math.pi / 4)
        compass = torch.stack([angles.cos(), angles.sin()], -1)
        # Compass forces reach the box's edge: diagonals are (±1, ±1), the strongest allowed.
        compass = compass / compass.abs().amax(-1, keepdim=True)
        self._compass = torch.cat([torch.zeros(1, 2, device=dev), compass])  # [9, 2]
        # Anti-aliased disc of the exploration radius in gain-map cells, summing to 1.
        radius = cfg.exploration_radius / cfg.map_size * self.gain_resolution
        half = math.ceil(radius + 0.5)
        offsets = torch.arange(-half, half + 1, device=dev, dtype=torch.float32)
        dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
        disc = (radius + 0.5 - (dx.square() + dy.square()).sqrt()).clamp(0, 1)
        self._disc = (disc / disc.sum())[None, None]  # [1, 1, k, k]

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            covered = self.covered_map()  # read once for the targets and the gains
            choice, has_target = self.assign(covered)
            desired = self.desired_velocity(choice, has_target)
            force = self.candidates(desired)  # [B, N, K, 2]
            pick = self.plan(force, desired, self.gain_map(covered))  # [B, N]
            if self.env.config.action_type == "discrete":
                action = pick  # the candidates are the discrete actions, in order
            else:
                index = pick[..., None, None].expand(-1, -1, 1, 2)
                action = force.gather(2, index).squeeze(2).clamp(-1.0, 1.0)
        tensordict.set(ACTION_KEY, action)
        return tensordict

    # ------------------------------------------------------------------ targets
    def covered_map(self) -> torch.Tensor:
        """1.0 where the raster's cell is covered, else 0.0, [B, 1, G, G] (row = y)."""
        return self.env.raster.covered_grid()[:, None].to(torch.float32)

    def frontier(self, covered: torch.Tensor | None = None) -> torch.Tensor:
        """Which coarse cells are still targets, [B, T] bool (T = coarse**2); ``covered`` is
        ``covered_map()`` when the caller has it."""
        covered = self.covered_map() if covered is None else covered
        fraction = F.adaptive_avg_pool2d(covered, self.coarse)  # [B, 1, C, C]
        return (fraction < self.explored_fraction).flatten(1)

    def assign(self, covered: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Auctions the frontier among the active agents (``covered`` as in ``frontier``).

        Returns each agent's target index [B, N] (int64) and whether it has one [B, N].
        """
        env = self.env
        pos, vel, active = env.pos, env.vel, env.active
        b, n = active.shape
        offset = self.targets[None, None] - pos[:, :, None]  # [B, N, T, 2]
        dist = offset.norm(dim=-1)
        speed = vel.norm(dim=-1, keepdim=True)
        cos = (offset * vel[:, :, None]).sum(-1) / (dist * speed).clamp(min=1e-9)
        cost = dist * (1.0 + self.heading_weight * (1.0 - cos) * (speed > 1e-3))
        # A unique tie-break by slot, so the auction never has two winners for one target.
        cost = cost + self.env._slots.to(cost.dtype)[None, :, None] * 1e-6
        open_ = self.frontier(covered)[:, None] & active[..., None]  # [B, N, T]
        cost = torch.where(open_, cost, math.inf)

        choice = torch.zeros(b, n, dtype=torch.int64, device=pos.device)
        assigned = torch.zeros(b, n, dtype=torch.bool, device=pos.device)
        closed = torch.zeros(b, self.targets.shape[0], dtype=torch.bool, device=pos.device)
        for _ in range(self.auction_rounds):
            best, pick = torch.where(closed[:, None], math.inf, cost).min(-1)  # [B, N]
            bid = torch.where(~assigned & torch.isfinite(best), best, math.inf)
            lowest = torch.full_like(closed, math.inf, dtype=bid.dtype)
            lowest = lowest.scatter_reduce(1, pick, bid, reduce="amin")  # [B, T]
            won = torch.isfinite(bid) & (bid == lowest.gather(1, pick))
            choice = torch.where(won, pick, choice)
            assigned |= won
            near = self._target_gap[pick] <= self.claim_radius  # [B, N, T], itself included
            closed |= (near & won[..., None]).any(1)
        # Agents the rounds left without a target share their cheapest one rather than idle.
        best, pick = cost.min(-1)
        leftover = ~assigned & torch.isfinite(best)
        return torch.where(leftover, pick, choice), assigned | leftover

    # ------------------------------------------------------------------ steering
    def desired_velocity(self, choice: torch.Tensor, has_target: torch.Tensor) -> torch.Tensor:
        """Velocity [B, N, 2] each agent should head at: see step 3 of the class doc.

        Teammates push (spreading the team is itself good for exploration), but walls and
        obstacles only slow the approach: the map next to them must be covered too.
        """
        env, cfg = self.env, self.env.config
        pos, vel, active = env.pos, env.vel, env.active
        to_goal = self.targets[choice] - pos  # [B, N, 2]
        heading = to_goal / to_goal.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        desired = heading * cfg.max_speed * has_target[..., None]

        # Teammates: repel from where they will be after this step.
        ahead = pos + vel * cfg.dt
        pair = active[:, :, None] & active[:, None, :] & self.env._not_self
        away = pos[:, :, None] - ahead[:, None]  # [B, N, N, 2]
        dist = away.norm(dim=-1).clamp(min=1e-9)
        strength = ((2 * cfg.body_radius + self.margin - dist) / self.margin).clamp(0, 1) * pair
        push = (away / dist[..., None] * strength[..., None]).sum(2)
        desired = desired + self.repulsion * cfg.max_speed * push

        near = active[:, :, None] & env.obstacle_active[:, None, :]  # [B, N, O]
        away = pos[:, :, None] - env.obstacles[:, None]
        dist = away.norm(dim=-1).clamp(min=1e-9)
        contact = cfg.body_radius + cfg.obstacle_radius
        desired = self._barrier(desired, away / dist[..., None], dist - contact, near)
        low, high = cfg.body_radius, cfg.map_size - cfg.body_radius
        gaps = torch.stack(  # distance to each wall's contact line, [B, N, 4]
            [pos[..., 0] - low, pos[..., 1] - low, high - pos[..., 0], high - pos[..., 1]], -1
        )
        eye = torch.eye(2, device=pos.device)
        normals = torch.cat([eye, -eye]).expand(*pos.shape[:2], 4, 2)  # pointing into the map
        desired = self._barrier(desired, normals, gaps, active[..., None])

        norm = desired.norm(dim=-1, keepdim=True)
        desired = desired * (cfg.max_speed / norm.clamp(min=cfg.max_speed))
        return desired * active[..., None]

    def _barrier(
        self, desired: torch.Tensor, unit: torch.Tensor, gap: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """Caps the approach speed of ``desired`` [B, N, 2] to hazards ``gap`` [B, N, M] away.

        ``unit`` [B, N, M, 2] points from each hazard to the agent; ``gap`` is the distance
        left before contact. Within ``barrier_margin`` of contact, the speed toward a hazard
        may be at most the max speed times the fraction of the margin left; the excess is
        removed and given back sideways, to the side the desired velocity leans to, so an
        agent heading straight at an obstacle goes around it instead of stopping in front.
        """
        cfg = self.env.config
        allowed = cfg.max_speed * (gap / self.barrier_margin).clamp(0, 1)
        toward = -(desired[:, :, None] * unit).sum(-1)
        excess = (toward - allowed).clamp(min=0) * valid  # [B, N, M]
        tangent = torch.stack([-unit[..., 1], unit[..., 0]], -1)
        side = (tangent * desired[:, :, None]).sum(-1).sign()
        side = torch.where(side == 0, torch.ones_like(side), side)
        correction = unit + tangent * side[..., None]
        return desired + (correction * excess[..., None]).sum(2)

    # ------------------------------------------------------------------ plan
    def candidates(self, desired: torch.Tensor) -> torch.Tensor:
        """First actions [B, N, K, 2] as forces in [-1, 1]^2 (K = 5 discrete, 10 continuous)."""
        env, cfg = self.env, self.env.config
        b, n = env.num_envs, env.n_agents
        if cfg.action_type == "discrete":
            return self.env._directions.expand(b, n, -1, -1)
        coast = env.vel * (1.0 - cfg.damping)
        exact = ((desired - coast) * cfg.mass / (cfg.dt * cfg.force_scale)).clamp(-1, 1)
        return torch.cat([exact[:, :, None], self._compass.expand(b, n, -1, -1)], 2)

    def gain_map(self, covered: torch.Tensor | None = None) -> torch.Tensor:
        """Uncovered fraction of an exploration disc centered on each cell, [B, 1, R, R].

        The raster is average-pooled to R x R (R = ``gain_resolution``) and convolved with an
        anti-aliased disc; outside the map counts as covered, so a disc against a wall is
        worth only its part inside the map. ``covered`` as in ``frontier``.
        """
        uncovered = 1.0 - (self.covered_map() if covered is None else covered)  # [B, 1, G, G]
        uncovered = F.adaptive_avg_pool2d(uncovered, self.gain_resolution)
        return F.conv2d(uncovered, self._disc, padding=self._disc.shape[-1] // 2)

    def plan(self, force: torch.Tensor, desired: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        """Index [B, N] into ``force`` [B, N, K, 2] of each agent's best first action.

        ``desired`` [B, N, 2] sets the carrot, ``gain`` [B, 1, R, R] is ``gain_map()``; see
        step 4 of the class doc. The sequences form a tree, evaluated level by level: a node
        at depth h stands for every sequence with its prefix, so each is rolled out once.
        """
        env, cfg = self.env, self.env.config
        pos, vel, active = env.pos, env.vel, env.active
        h_len = self.horizon
        brake = cfg.force_scale / cfg.mass * cfg.dt
        if cfg.action_type == "discrete":
            brake = brake / math.sqrt(2.0)  # one axis at a time: 1/sqrt(2) against 45 degrees
        eps = 0.1 * cfg.body_radius
        low, high = cfg.body_radius + eps, cfg.map_size - cfg.body_radius - eps
        hit_obstacle = cfg.body_radius + cfg.obstacle_radius + eps
        # A teammate's own actions may move it up to a force step from any guess.
        hit_mate = 2 * cfg.body_radius + eps + 0.5 * brake * cfg.dt
        far = 4.0 * cfg.map_size  # where absent bodies are put, instead of masking them out

        def room(approach: torch.Tensor) -> torch.Tensor:
            """What one step of the hardest braking leaves of an approach speed, as a distance."""
            return ((1.0 - cfg.damping) * approach.clamp(min=0) - brake).clamp(min=0) * cfg.dt

        ok, index = self._nearest(env.obstacles, env.obstacle_active[:, None, :])
        ok = (ok & active[..., None])[..., None]
        obstacles = torch.where(ok, self._gather(env.obstacles, index), far)  # [B, N, k, 2]
        mate_ok, mate_index = self._nearest(pos, active[:, None, :] & self.env._not_self)
        mate_ok = mate_ok & active[..., None]

        def mates_along(paths: torch.Tensor) -> torch.Tensor:
            """The nearest teammates' ``paths`` [B, N, H, 2], per agent: [B, N, k, H, 2]."""
            seen = self._gather(paths.flatten(2), mate_index).unflatten(-1, (h_len, 2))
            return torch.where(mate_ok[..., None, None], seen, far)

        decay = (1.0 - cfg.damping) ** torch.arange(1, h_len + 1, device=pos.device)
        coasting = pos[:, :, None] + vel[:, :, None] * (decay.cumsum(0)[:, None] * cfg.dt)
        coasting = mates_along(coasting)  # [B, N, k, H, 2]

        # Level h holds positions and velocities [B, N, C_h, 2], C_h = K * 5**h.
        p, v, first = pos[:, :, None], vel[:, :, None], force.shape[2]
        levels, hazard, gains = [], [], []
        for h in range(h_len):
            if h > 0:  # every node branches into the discrete forces
                p, v, force = p[..., None, :], v[..., None, :], self.env._directions
            v = v * (1.0 - cfg.damping) + force * (cfg.force_scale / cfg.mass * cfg.dt)
            v = v * (cfg.max_speed / v.norm(dim=-1, keepdim=True).clamp(min=cfg.max_speed))
            p = p + v * cfg.dt
            if h > 0:
                p, v = p.flatten(2, 3), v.flatten(2, 3)
            end = room if h == h_len - 1 else None  # room to brake is needed at the end only
            if end is None:
                wall = (low - p).clamp(min=0) + (p - high).clamp(min=0)
            else:
                wall = (low - p + room(-v)).clamp(min=0) + (p + room(v) - high).clamp(min=0)
            known = wall.sum(-1) + self._intrusion(p, v, obstacles, hit_obstacle, end)
            guess = self._intrusion(p, v, coasting[..., h, :], hit_mate, end)
            levels.append((p, v, end))
            hazard.append(100.0 * known + guess)
            gains.append(self._sample(gain, p))
        leaves = levels[-1][0].shape[2]

        def to_leaves(per_level: list[torch.Tensor]) -> torch.Tensor:
            """Sums values [B, N, C_h] over each leaf's ancestors (itself included), [B, N, S]."""
            return sum(x.repeat_interleave(leaves // x.shape[-1], -1) for x in per_level)

        # Full speed even when the target is near: it moves on once covered, and slowing down
        # for every small coarse cell would crawl.
        carrot = (pos + desired * (cfg.dt * h_len)).clamp(self._inset, cfg.map_size - self._inset)
        step = cfg.max_speed * cfg.dt
        miss = (levels[-1][0] - carrot[:, :, None]).square().sum(-1) / step**2  # in steps^2
        score = miss - self.gain_weight * to_leaves(gains)
        score = score + self.safety_penalty * to_leaves(hazard)  # [B, N, S]
        best = score.argmin(-1)  # [B, N]
        if self.replan:
            chosen = [self._ancestor(p, best, leaves) for p, _, _ in levels]
            planned = mates_along(torch.stack(chosen, 2) * active[..., None, None])
            crowd = [
                self._intrusion(p, v, planned[..., h, :], hit_mate, end)
                for h, (p, v, end) in enumerate(levels)
            ]
            best = (score + self.safety_penalty * to_leaves(crowd)).argmin(-1)
        return best // (leaves // first)

    # ------------------------------------------------------------------ helpers
    def _nearest(
        self, points: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether each is valid [B, N, k] and the indices [B, N, k] of the ``nearest`` valid
        ``points`` [B, M, 2] to each agent (``valid`` [B, N, M]); k = min(nearest, M)."""
        dist = torch.where(valid, torch.cdist(self.env.pos, points), math.inf)  # [B, N, M]
        index = dist.topk(min(self.nearest, dist.shape[-1]), dim=-1, largest=False).indices
        return valid.expand_as(dist).gather(2, index), index

    @staticmethod
    def _gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``values`` [B, M, D] at ``index`` [B, N, k], [B, N, k, D]."""
        n, d = index.shape[1], values.shape[-1]
        wide = index[..., None].expand(-1, -1, -1, d)
        return values[:, None].expand(-1, n, -1, -1).gather(2, wide)

    def _sample(self, gain: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """The gain map [B, 1, R, R] at ``points`` [B, N, C, 2], bilinear: [B, N, C]."""
        where = points / self.env.config.map_size * 2.0 - 1.0  # grid_sample's [-1, 1], x first
        return F.grid_sample(gain, where, align_corners=False).squeeze(1)

    @staticmethod
    def _ancestor(p: torch.Tensor, leaf: torch.Tensor, leaves: int) -> torch.Tensor:
        """Position [B, N, 2] in one level (``p`` [B, N, C, 2]) of the ancestor of ``leaf``."""
        node = leaf // (leaves // p.shape[2])
        return p.gather(2, node[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)

    @staticmethod
    def _intrusion(
        p: torch.Tensor,
        v: torch.Tensor,
        others: torch.Tensor,
        contact: float,
        room: Callable[[torch.Tensor], torch.Tensor] | None,
    ) -> torch.Tensor:
        """Summed depth [B, N, C] by which nodes at ``p`` [B, N, C, 2] come within ``contact``
        of ``others`` [B, N, k, 2]; with ``room``, counting the distance the node's velocity
        ``v`` [B, N, C, 2] still needs to brake toward each of them."""
        rel = p[:, :, :, None] - others[:, :, None]  # [B, N, C, k, 2]
        dist = rel.norm(dim=-1)
        depth = contact - dist
        if room is not None:
            approach = -(rel * v[:, :, :, None]).sum(-1) / dist.clamp(min=1e-9)
            depth = depth + room(approach)
        return depth.clamp(min=0).sum(-1)


def run_episodes(env: ExplorationEnv, policy, episodes: int) -> dict[str, torch.Tensor]:
    """Runs ``ceil(episodes / env.num_envs)`` batched rollouts of ``config.max_steps`` steps.

    Returns per-episode tensors [episodes] (on the CPU), at the end of each episode:
    ``exploration_rate``, ``collisions``, ``obstacle_collisions``, ``reward`` (the agents'
    returns summed, divided by the number of distinct agents active in the episode) and
    ``success`` (bool: no obstacle collision and ``exploration_rate >= 0.9``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    steps = env.config.max_steps
    parts: dict[str, list[torch.Tensor]] = {key: [] for key in METRICS}
    for _ in range(math.ceil(episodes / env.num_envs)):
        with torch.no_grad():
            td = env.rollout(steps, policy, auto_reset=True, break_when_any_done=False)
        last = td["next"][:, -1]  # [B]
        # Agents are told apart by id, since a freed slot may be reused: ids run 0..k-1.
        ids = torch.where(td["agents", "mask"], td["agents", "id"], -1)  # [B, T, N]
        entered = (ids.flatten(1).amax(1) + 1).clamp(min=1)
        total = td["next", "agents", "reward"].sum((1, 2, 3))  # [B]
        rate = last["exploration_rate"].float()
        obstacle_hits = last["obstacle_collisions"].float()
        metrics = {
            "exploration_rate": rate,
            "collisions": last["collisions"].float(),
            "obstacle_collisions": obstacle_hits,
            "reward": total / entered.to(total.dtype),
            "success": (obstacle_hits == 0) & (rate >= SUCCESS_EXPLORATION_RATE),
        }
        for key, value in metrics.items():
            parts[key].append(value.cpu())
    return {key: torch.cat(chunks)[:episodes] for key, chunks in parts.items()}
