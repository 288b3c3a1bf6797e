"""The exploration task as a batched TorchRL environment (paper §3.4-3.6 and §4.1, SPEC §1).

One step, every tensor batched over environments [B] and agent slots [N]:

    actions -> MPE physics (forces, contacts, damping, speed cap, walls)
            -> collisions (agent-agent, agent-obstacle, agent-wall)
            -> coverage (the raster: new area and already-explored area of each disc)
            -> reward R = info_gain + C * r_coll + F(S_inter)
            -> life cycle (departures, obstacle spawns, arrivals)
            -> observations

Agents live in ``n_agents_max`` fixed slots; ``("agents", "mask")`` says which are active. A
slot freed by a departure can be taken by a later arrival; ``("agents", "id")`` tells the
agents of one episode apart (the order in which they arrived) and ``("agents", "departed")``
marks the step at which an agent's battery ran out, which is terminal for that agent.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mamecs.envs import kernels, step_kernel
from mamecs.envs.config import DISCRETE_DIRECTIONS, ExplorationConfig
from mamecs.envs.coverage import CoverageRaster
from mamecs.envs.geometry import lens_area, repeated_coverage_reward
from mamecs.envs.kernels import resolve_backend

METRIC_KEYS = ("exploration_rate", "collisions", "obstacle_collisions", "new_area")


class Advance(NamedTuple):
    """What a step leaves to ``ExplorationEnv._output`` beyond the state."""

    departed: torch.Tensor  # [B, N, 1]: the agents whose battery ran out at this step
    team_gain: torch.Tensor  # [B]: the team's new area
    info_gain: torch.Tensor  # [B, N]
    reward: torch.Tensor  # [B, N]
    observation: torch.Tensor | None = None  # [B, N, D], where the step computed it


class ExplorationEnv(EnvBase):
    """Decentralised multi-robot exploration of the unit map, batched over ``num_envs``.

    Args:
        config: the task; ``ExplorationConfig()`` (16 agents at most) when None.
        num_envs: environments simulated at once, the env's ``batch_size``.
        device: where every tensor lives.
        seed: seeds the env's own generator; None draws it from torch's global RNG.
        backend: ``"torch"`` steps with whole-tensor torch ops (any device); ``"numba"`` with
            the compiled per-environment loops of ``mamecs.envs.kernels`` (CPU only, several
            times faster there; the same raster, physics and distances up to float32
            rounding); ``"auto"`` picks numba on a CPU.
        **overrides: keys of ``ExplorationConfig`` to replace in ``config``.
    """

    def __init__(
        self,
        config: ExplorationConfig | None = None,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        backend: str = "auto",
        **overrides: Any,
    ) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.config = cfg = ExplorationConfig.from_overrides(config, **overrides)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.backend = resolve_backend(backend, self.device)
        self.num_envs = num_envs
        self.n_agents = cfg.n_agents_max
        self.n_obstacles = cfg.obstacle_capacity
        self._generator = torch.Generator(device=self.device)
        self._make_constants()
        self._make_state()
        self._make_specs()
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # ------------------------------------------------------------------ set-up
    def _make_constants(self) -> None:
        cfg, dev = self.config, self.device
        self._directions = torch.tensor(DISCRETE_DIRECTIONS, device=dev)
        # The compiled physics' inputs for whichever action type is not in use.
        self._moves = self._directions * cfg.force_scale  # as _action_force rounds it
        self._no_moves = torch.zeros(0, 2, device=dev)
        self._no_actions = torch.zeros(1, 1, dtype=torch.int64, device=dev)
        self._no_force = torch.zeros(1, 1, 2, device=dev)
        # The compiled step's random inputs on a step that draws none.
        self._no_candidates = np.zeros((0, 0, 0, 2), np.float32)
        self._no_keys = np.zeros((0, 4), np.float32)
        self._arrival_points = torch.tensor(cfg.arrival_points(), device=dev)  # [4, 2]
        self._patch_offsets = torch.linspace(
            -cfg.patch_extent, cfg.patch_extent, cfg.patch_size, device=dev
        )  # along either axis of the egocentric patch
        self._slots = torch.arange(self.n_agents, device=dev)
        self._not_self = ~torch.eye(self.n_agents, dtype=torch.bool, device=dev)

    def _make_state(self) -> None:
        cfg, dev = self.config, self.device
        b, n, o, k = self.num_envs, self.n_agents, self.n_obstacles, cfg.trajectory_length
        self.raster = CoverageRaster(
            b,
            cfg.raster_resolution,
            box=(0.0, 0.0, cfg.map_size, cfg.map_size),
            max_radius=max(cfg.exploration_radius, cfg.obstacle_radius),
            device=dev,
            backend=self.backend,
        )
        self.pos = torch.zeros(b, n, 2, device=dev)
        self.vel = torch.zeros(b, n, 2, device=dev)
        self.active = torch.zeros(b, n, dtype=torch.bool, device=dev)
        self.age = torch.zeros(b, n, dtype=torch.int64, device=dev)
        self.agent_id = torch.full((b, n), -1, dtype=torch.int64, device=dev)
        self.trail = torch.zeros(b, n, k, 2, device=dev)  # last k positions, oldest first
        self.next_id = torch.zeros(b, dtype=torch.int64, device=dev)
        self.obstacles = torch.zeros(b, o, 2, device=dev)
        self.obstacle_active = torch.zeros(b, o, dtype=torch.bool, device=dev)
        self.step_count = torch.zeros(b, dtype=torch.int64, device=dev)
        # A host copy of step_count: it tells whether any env has arrivals or new obstacles
        # this step without a device sync (it only needs one at reset).
        self._host_steps = np.zeros(b, dtype=np.int64)
        self.collisions = torch.zeros(b, dtype=torch.float32, device=dev)
        self.obstacle_collisions = torch.zeros(b, dtype=torch.float32, device=dev)
        # Every disc of the episode, for rendering and for checks against the exact area.
        self.path = torch.zeros(b, cfg.max_steps + 1, n, 2, device=dev)
        self.path_active = torch.zeros(b, cfg.max_steps + 1, n, dtype=torch.bool, device=dev)

    def _make_specs(self) -> None:
        cfg, dev = self.config, self.device
        b, n = self.num_envs, self.n_agents
        if cfg.action_type == "discrete":
            action = Categorical(cfg.n_actions, shape=(b, n), dtype=torch.int64, device=dev)
        else:
            action = Bounded(-1.0, 1.0, shape=(b, n, 2), device=dev)
        self.full_action_spec = Composite(
            agents=Composite(action=action, shape=(b, n)), shape=(b,), device=dev
        )
        self.full_observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((b, n, cfg.observation_dim), device=dev),
                mask=Categorical(2, shape=(b, n), dtype=torch.bool, device=dev),
                id=Unbounded((b, n), dtype=torch.int64, device=dev),
                departed=Categorical(2, shape=(b, n, 1), dtype=torch.bool, device=dev),
                info_gain=Unbounded((b, n, 1), device=dev),
                shape=(b, n),
            ),
            **{key: Unbounded((b,), device=dev) for key in METRIC_KEYS},
            shape=(b,),
            device=dev,
        )
        self.full_reward_spec = Composite(
            agents=Composite(reward=Unbounded((b, n, 1), device=dev), shape=(b, n)),
            shape=(b,),
            device=dev,
        )
        # Agent-level done keys mirror the episode's (as in VMAS): an agent's own end is
        # ("agents", "departed"), which must not trigger a reset of the environment.
        flags = ("done", "terminated", "truncated")
        done = {key: Categorical(2, shape=(b, 1), dtype=torch.bool, device=dev) for key in flags}
        agents_done = {
            key: Categorical(2, shape=(b, n, 1), dtype=torch.bool, device=dev) for key in flags
        }
        self.full_done_spec = Composite(
            agents=Composite(**agents_done, shape=(b, n)), **done, shape=(b,), device=dev
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._generator.manual_seed(int(seed))

    def set_progress(self, progress: float) -> None:
        """Moves the obstacle curriculum (SPEC: (m, n) by training progress in [0, 1])."""
        if not (0.0 <= float(progress) <= 1.0):
            raise ValueError(f"progress must be in [0, 1], got {progress!r}")
        self.config = ExplorationConfig.from_overrides(self.config, progress=float(progress))

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = mask.reshape(self.num_envs).to(torch.bool)
        self._host_steps[mask.cpu().numpy()] = 0
        cfg = self.config
        m2, m3 = mask[:, None], mask[:, None, None]
        self.raster.reset(mask)
        self.step_count.masked_fill_(mask, 0)
        self.collisions.masked_fill_(mask, 0.0)
        self.obstacle_collisions.masked_fill_(mask, 0.0)
        self.next_id.masked_fill_(mask, 0)
        self.pos.masked_fill_(m3, 0.0)
        self.vel.masked_fill_(m3, 0.0)
        self.age.masked_fill_(m2, 0)
        self.active.masked_fill_(m2, False)
        self.agent_id.masked_fill_(m2, -1)
        self.obstacle_active.masked_fill_(m2, False)
        self.path_active.masked_fill_(m3, False)
        # The initial agents enter at the arrival points, one each.
        first = torch.rand(self.num_envs, 4, generator=self._generator, device=self.device)
        order = first.argsort(-1)  # a random subset when fewer than 4 start
        initial = mask[:, None] & (self._slots < cfg.n_agents_initial)
        self._enter(initial, order)
        self._spawn_obstacles(mask, cfg.n_obstacles_initial)
        self._record_path()
        no_departures = torch.zeros(
            self.num_envs, self.n_agents, 1, dtype=torch.bool, device=self.device
        )
        zeros = torch.zeros(self.num_envs, device=self.device)
        no_gain = torch.zeros(self.num_envs, self.n_agents, device=self.device)
        return self._output(no_departures, zeros, no_gain, reward=None)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._output(*self._advance(tensordict.get(("agents", "action"), None)))

    def _advance(self, action: torch.Tensor | None) -> Advance:
        """Advances every env one step; returns what ``_output`` needs beyond the state.

        Split from ``_step`` so that the PettingZoo adapter can read the state directly
        instead of through the output tensordict.
        """
        cfg = self.config
        if cfg.validate_actions:
            self._check_action(action)
        if self.backend == "numba":
            return self._advance_compiled(action)
        active = self.active
        previous = self.pos
        force = self._action_force(action) * active[..., None] + self._contact_force()
        wall_hit = self._integrate(force)
        agent_hits, obstacle_hits = self._collisions()
        self.trail = torch.cat([self.trail[:, :, 1:], previous[:, :, None]], 2)
        hits = agent_hits + obstacle_hits + wall_hit  # per agent, [B, N]

        new_area, seen_area = self.raster.stamp(self.pos, active, cfg.exploration_radius)
        s_inter = seen_area if cfg.overlap_with == "explored" else self._agent_overlap()
        info_gain = new_area / cfg.disc_area  # entropy drop, in units of one disc area
        reward = (
            cfg.info_gain_scale * info_gain
            + cfg.collision_reward * hits
            + repeated_coverage_reward(
                s_inter, cfg.exploration_radius, cfg.coverage_r1, cfg.coverage_r2, cfg.coverage_r3
            )
        ) * active

        # Episode counters: an agent-agent collision is one event for the pair.
        self.collisions += agent_hits.sum(1) / 2 + obstacle_hits.sum(1) + wall_hit.sum(1)
        self.obstacle_collisions += obstacle_hits.sum(1)
        team_gain = new_area.sum(1)

        self.age += active.long()
        self.step_count += 1
        self._host_steps += 1
        departed = active & (self.age >= cfg.lifetime)
        self.active = active & ~departed
        ongoing = self.step_count < cfg.max_steps
        m, n = cfg.obstacle_stage()
        if self._any_env_at(m):
            self._spawn_obstacles(ongoing & (self.step_count % m == 0), n)
        if self._any_env_at(cfg.arrival_every):
            self._arrive(ongoing & (self.step_count % cfg.arrival_every == 0), departed)
        self._record_path(departed)
        return Advance(departed[..., None], team_gain, info_gain, reward)

    def _advance_compiled(self, action: torch.Tensor) -> Advance:
        """``_advance`` and ``_observe`` through ``step_kernel.step_envs``, one pass per env."""
        cfg, raster = self.config, self.raster
        b, n = self.num_envs, self.n_agents
        self._host_steps += 1
        # The torch step's random draws, in its order and on the steps where it draws them.
        m, count = cfg.obstacle_stage()
        candidates = self._no_candidates
        if count > 0 and self._any_env_at(m):
            candidates = self._spawn_candidates(count).numpy()
        keys = self._no_keys
        if self._any_env_at(cfg.arrival_every):
            keys = self._arrival_keys().numpy()
        actions, moves, force = self._compiled_actions(action)
        # New tensors for the state that the torch step replaces rather than updates, so that
        # no one holding the old ones sees them change.
        self.pos, self.vel, self.active = self.pos.clone(), self.vel.clone(), self.active.clone()
        self.trail = self.trail.clone(memory_format=torch.contiguous_format)
        reward = torch.empty(b, n)
        info_gain = torch.empty(b, n)
        team_gain = torch.empty(b)
        departed = torch.empty(b, n, dtype=torch.bool)
        observation = torch.empty(b, n, cfg.observation_dim)
        step_kernel.step_envs(
            self.pos.numpy(),
            self.vel.numpy(),
            self.trail.numpy(),
            self.active.numpy(),
            self.age.numpy(),
            self.agent_id.numpy(),
            self.next_id.numpy(),
            self.step_count.numpy(),
            self.obstacles.numpy(),
            self.obstacle_active.numpy(),
            self.collisions.numpy(),
            self.obstacle_collisions.numpy(),
            self.path.numpy(),
            self.path_active.numpy(),
            raster.bit_words(),
            raster.covered_cells.numpy(),
            actions,
            moves,
            force,
            candidates,
            keys,
            self._arrival_points.numpy(),
            self._patch_offsets.numpy(),
            self._physics(),
            self._rules(),
            self._view(),
            raster.compiled_grid(cfg.exploration_radius),
            raster.compiled_grid(cfg.obstacle_radius),
            *raster.stamp_scratch(),
            reward.numpy(),
            info_gain.numpy(),
            team_gain.numpy(),
            departed.numpy(),
            observation.numpy(),
        )
        # The kernel leaves a disc that is not a number unstamped; only an unchecked action
        # (validate_actions off) can make one. numpy's test of the whole array is the cheap one.
        if not np.isfinite(self.pos.numpy()).all():
            lost = ~torch.isfinite(self.pos).all(-1) & (self.active | departed)
            if lost.any():
                raise ValueError(
                    f"agent positions must be finite, got {self.pos[lost][:4].tolist()} in "
                    f"envs {lost.any(1).nonzero().flatten()[:4].tolist()} (an unchecked action?)"
                )
        return Advance(departed[..., None], team_gain, info_gain, reward, observation)

    def _rules(self) -> step_kernel.Rules:
        cfg, f32 = self.config, np.float32
        m, count = cfg.obstacle_stage()
        r = cfg.exploration_radius
        s2, s3 = (math.pi - 2.0) * r * r, math.pi * r * r  # repeated_coverage_reward's
        return step_kernel.Rules(
            lifetime=cfg.lifetime,
            max_steps=cfg.max_steps,
            spawn_every=m,
            spawn_count=count,
            arrival_every=cfg.arrival_every,
            arrivals_per_wave=cfg.arrivals_per_wave,
            spawn_gap2=f32((cfg.body_radius + cfg.obstacle_radius) ** 2),
            arrival_gap2=f32((2 * cfg.body_radius) ** 2),
            cell_area=self.raster.cell_area,
            disc_area=f32(cfg.disc_area),
            info_gain_scale=f32(cfg.info_gain_scale),
            collision_reward=f32(cfg.collision_reward),
            overlap_agents=cfg.overlap_with == "agents",
            radius=r,
            r1=f32(cfg.coverage_r1),
            r3=f32(cfg.coverage_r3),
            s2=f32(s2),
            s3=f32(s3),
            rising_slope=f32((cfg.coverage_r2 - cfg.coverage_r1) / s2),
            falling_curve=f32((cfg.coverage_r2 - cfg.coverage_r3) / (s2 - s3) ** 2),
        )

    # ------------------------------------------------------------------ physics
    def _check_action(self, action: torch.Tensor) -> None:
        cfg = self.config
        shape = (self.num_envs, self.n_agents) + (() if cfg.action_type == "discrete" else (2,))
        if action is None:
            raise KeyError('missing ("agents", "action") in the tensordict passed to step')
        if tuple(action.shape) != shape:
            raise ValueError(
                f'("agents", "action") must have shape {shape}, got {tuple(action.shape)}'
            )
        if cfg.action_type == "discrete":
            if action.dtype.is_floating_point or action.dtype == torch.bool:
                raise TypeError(
                    f'discrete ("agents", "action") must be integer, got {action.dtype}'
                )
            bad = (action < 0) | (action >= cfg.n_actions)
            if bad.any():
                raise ValueError(
                    f'("agents", "action") must be in [0, {cfg.n_actions}), '
                    f"got {action[bad][:4].tolist()}"
                )
        else:
            if not action.dtype.is_floating_point:
                raise TypeError(
                    f'continuous ("agents", "action") must be float, got {action.dtype}'
                )
            bad = ~torch.isfinite(action) | (action.abs() > 1.0)
            if bad.any():
                raise ValueError(
                    f'continuous ("agents", "action") must be finite and in [-1, 1], '
                    f"got {action[bad][:4].tolist()}"
                )

    def _action_force(self, action: torch.Tensor) -> torch.Tensor:
        """The force each agent's action applies, [B, N, 2]."""
        cfg = self.config
        if cfg.action_type == "discrete":
            return self._directions[action.long().clamp(0, cfg.n_actions - 1)] * cfg.force_scale
        return action.to(self.pos.dtype) * cfg.force_scale

    def _contact_force(self) -> torch.Tensor:
        """MPE's soft contact forces between overlapping bodies, [B, N, 2]; obstacles are fixed.

        A pair farther than ``contact_cutoff`` margins beyond touching pushes with zero force
        (the compiled step then skips its square root and exponential).
        """
        cfg = self.config
        if cfg.contact_force == 0.0:
            return torch.zeros_like(self.pos)

        def push(delta: torch.Tensor, dist_min: float, valid: torch.Tensor) -> torch.Tensor:
            dist = delta.norm(dim=-1).clamp(min=1e-9)
            z = -(dist - dist_min) / cfg.contact_margin
            depth = cfg.contact_margin * torch.nn.functional.softplus(z)
            valid = valid & (z >= -cfg.contact_cutoff)
            return (cfg.contact_force * depth / dist * valid)[..., None] * delta

        pair = self.active[:, :, None] & self.active[:, None, :] & self._not_self
        delta = self.pos[:, :, None] - self.pos[:, None, :]  # from j to i, [B, N, N, 2]
        force = push(delta, 2 * cfg.body_radius, pair).sum(2)
        near = self.active[:, :, None] & self.obstacle_active[:, None, :]
        delta = self.pos[:, :, None] - self.obstacles[:, None, :]  # [B, N, O, 2]
        force = force + push(delta, cfg.body_radius + cfg.obstacle_radius, near).sum(2)
        return force * self.active[..., None]

    def _integrate(self, force: torch.Tensor) -> torch.Tensor:
        """Damping, acceleration, speed cap and walls; returns which agents touched a wall."""
        cfg = self.config
        vel = self.vel * (1.0 - cfg.damping) + force / cfg.mass * cfg.dt
        speed = vel.norm(dim=-1, keepdim=True)
        vel = vel * (cfg.max_speed / speed.clamp(min=cfg.max_speed))
        moved = self.pos + vel * cfg.dt
        low, high = cfg.body_radius, cfg.map_size - cfg.body_radius
        outside = (moved <= low) | (moved >= high)  # touching the wall counts, SPEC §1
        self.pos = torch.where(self.active[..., None], moved.clamp(low, high), self.pos)
        self.vel = torch.where(outside, 0.0, vel) * self.active[..., None]
        return (outside.any(-1) & self.active).float()

    def _collisions(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per agent, the agents and the obstacles whose bodies overlap its own, [B, N] each."""
        cfg = self.config
        pair = self.active[:, :, None] & self.active[:, None, :] & self._not_self
        dist = torch.cdist(self.pos, self.pos)
        agent_hits = ((dist < 2 * cfg.body_radius) & pair).sum(-1).float()
        near = self.active[:, :, None] & self.obstacle_active[:, None, :]
        dist = torch.cdist(self.pos, self.obstacles)
        obstacle_hits = ((dist < cfg.body_radius + cfg.obstacle_radius) & near).sum(-1).float()
        return agent_hits, obstacle_hits

    def _move_compiled(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``_action_force``, ``_contact_force``, ``_integrate``, ``_collisions`` and the trail's
        move in one compiled pass; returns (wall_hit, agent_hits, obstacle_hits), [B, N] each.
        The compiled step moves the bodies itself (the same ``kernels._move_env``): this is
        the physics alone, for the tests that pin it against torch's."""
        b, n = self.num_envs, self.n_agents
        # New tensors, not writes into the old ones, as the torch step makes them.
        self.pos, self.vel, self.trail = self.pos.clone(), self.vel.clone(), self.trail.clone()
        hits = torch.empty(3, b, n)
        kernels.advance_bodies(
            self.pos.numpy(),
            self.vel.numpy(),
            self.trail.numpy(),
            self.active.numpy(),
            *self._compiled_actions(action),
            self.obstacles.numpy(),
            self.obstacle_active.numpy(),
            self._physics(),
            *hits.numpy(),
        )
        return hits[0], hits[1], hits[2]

    def _compiled_actions(self, action: torch.Tensor) -> tuple[np.ndarray, ...]:
        """The action as the compiled physics takes it: (indices [B, N], moves [K, 2],
        force [B, N, 2]), the unused ones placeholders."""
        cfg = self.config
        b, n = self.num_envs, self.n_agents
        # Broadcast as the torch step would, so that the kernel (which does not check its
        # bounds) reads [B, N] entries; a shape that does not broadcast raises here.
        if cfg.action_type == "discrete":  # the kernel looks the moves up
            actions, moves, force = action.to(torch.int64).expand(b, n), self._moves, self._no_force
        else:
            actions, moves = self._no_actions, self._no_moves
            force = self._action_force(action).detach().expand(b, n, 2)
        return actions.contiguous().numpy(), moves.numpy(), force.contiguous().numpy()

    def _physics(self) -> kernels.Physics:
        cfg, f32 = self.config, np.float32
        return kernels.Physics(
            strength=f32(cfg.contact_force),
            margin=f32(cfg.contact_margin),
            cutoff=f32(cfg.contact_cutoff),
            agent_gap=f32(2 * cfg.body_radius),
            obstacle_gap=f32(cfg.body_radius + cfg.obstacle_radius),
            keep=f32(1.0 - cfg.damping),
            mass=f32(cfg.mass),
            dt=f32(cfg.dt),
            max_speed=f32(cfg.max_speed),
            low=f32(cfg.body_radius),
            high=f32(cfg.map_size - cfg.body_radius),
        )

    def _agent_overlap(self) -> torch.Tensor:
        """S_inter read as the overlap with the other agents' current discs, [B, N]."""
        r = self.config.exploration_radius
        pair = self.active[:, :, None] & self.active[:, None, :] & self._not_self
        overlap = lens_area(torch.cdist(self.pos, self.pos), r, r) * pair
        return overlap.sum(-1).clamp(max=math.pi * r * r)

    # ------------------------------------------------------------------ life cycle
    def _any_env_at(self, period: int) -> bool:
        """Whether some ongoing env is at a multiple of ``period`` steps (host-side, no sync)."""
        steps = self._host_steps
        return bool(((steps % period == 0) & (steps < self.config.max_steps)).any())

    def _enter(self, slots: torch.Tensor, point_order: torch.Tensor) -> None:
        """Agents enter ``slots`` [B, N]; the k-th entering slot takes ``point_order[:, k]``."""
        rank = (slots.cumsum(1) - 1).clamp(0, point_order.shape[1] - 1)
        point = point_order.gather(1, rank)  # [B, N]
        start = self._arrival_points[point]
        self.pos = torch.where(slots[..., None], start, self.pos)
        self.vel = torch.where(slots[..., None], 0.0, self.vel)
        self.trail = torch.where(slots[..., None, None], start[:, :, None], self.trail)
        self.age = torch.where(slots, 0, self.age)
        ids = self.next_id[:, None] + slots.cumsum(1) - 1
        self.agent_id = torch.where(slots, ids, self.agent_id)
        self.next_id += slots.sum(1)
        self.active = self.active | slots
        # An agent sees the disc it enters, but nobody acted for it: no one is credited.
        # Only the few entering discs are stamped, gathered to the front of each env's row.
        k = min(point_order.shape[1], self.n_agents)
        order = torch.sort(slots.to(torch.uint8), dim=1, descending=True, stable=True)
        first = order.indices[:, :k]
        entering = self.pos.gather(1, first[..., None].expand(-1, -1, 2))
        self.raster.stamp(entering, slots.gather(1, first), self.config.exploration_radius)

    def _arrive(self, wave: torch.Tensor, departed: torch.Tensor) -> None:
        """Up to ``arrivals_per_wave`` agents per env in ``wave`` [B], at free arrival points.

        A slot freed by a departure this step [B, N] is taken from the next step on, so that
        every slot holds one agent per step and the departed agent's last disc is recorded.
        """
        cfg = self.config
        # A point is occupied by an active body closer than 2 r, from squared distances, x
        # and y apart: torch's norm over a last dim of 2 costs more than the rest of the wave.
        points = self._arrival_points  # [4, 2]
        dx = self.pos[..., 0, None] - points[:, 0]  # [B, N, 4]
        dy = self.pos[..., 1, None] - points[:, 1]
        near = dx.square_().add_(dy.square_()) < (2 * cfg.body_radius) ** 2
        occupied = (near & self.active[..., None]).any(1)
        keys = self._arrival_keys()
        order = (keys + occupied.float() * 2.0).argsort(stable=True)  # free first, shuffled
        free_points = (~occupied).sum(1)
        free_slots = ~self.active & ~departed
        room = torch.minimum(free_points, torch.full_like(free_points, cfg.arrivals_per_wave))
        room = room * wave
        slots = free_slots & (free_slots.cumsum(1) <= room[:, None])
        self._enter(slots, order)

    def _spawn_obstacles(self, where: torch.Tensor, count: int) -> None:
        """Adds ``count`` obstacles to the envs in ``where`` [B], never on an agent.

        Each obstacle takes the first of ``obstacle_spawn_tries`` uniform candidates that
        overlaps no active agent and no arrival point; if none does, it is skipped.
        """
        cfg = self.config
        if count == 0:
            return
        b, rad = self.num_envs, cfg.obstacle_radius
        cand = self._spawn_candidates(count)
        gap2 = (cfg.body_radius + rad) ** 2
        # Squared distances, x and y apart: no [B, c, t, N, 2] temporary and no square root.
        cx, cy = cand[..., 0, None], cand[..., 1, None]  # [B, c, t, 1]
        px, py = self.pos[:, None, None, :, 0], self.pos[:, None, None, :, 1]  # [B, 1, 1, N]
        to_agents = (cx - px).square_().add_((cy - py).square_())  # [B, c, t, N]
        clear = ((to_agents >= gap2) | ~self.active[:, None, None]).all(-1)
        points = self._arrival_points
        to_points = (cx - points[:, 0]).square_().add_((cy - points[:, 1]).square_())
        clear &= (to_points >= gap2).all(-1)
        found = clear.any(-1) & where[:, None]  # [B, c]
        pick = clear.float().argmax(-1)  # first clear candidate
        chosen = cand.gather(2, pick[..., None, None].expand(b, count, 1, 2)).squeeze(2)
        n_now = self.obstacle_active.sum(1, keepdim=True)
        slot = n_now + found.cumsum(1) - 1  # [B, c]
        found &= slot < self.n_obstacles
        into = (slot[..., None] == torch.arange(self.n_obstacles, device=self.device)) & found[
            ..., None
        ]
        placed = into.any(1)  # [B, O]
        position = (into[..., None].float() * chosen[:, :, None]).sum(1)
        self.obstacles = torch.where(placed[..., None], position, self.obstacles)
        self.obstacle_active = self.obstacle_active | placed
        # An obstacle's footprint counts as known map (el_rate = explored ∪ obstacles).
        self.raster.stamp(chosen, found, rad)

    def _arrival_keys(self) -> torch.Tensor:
        """Random keys [B, 4] that shuffle the arrival points."""
        return torch.rand(self.num_envs, 4, generator=self._generator, device=self.device)

    def _spawn_candidates(self, count: int) -> torch.Tensor:
        """``obstacle_spawn_tries`` uniform positions [B, count, tries, 2] per new obstacle."""
        cfg, rad = self.config, self.config.obstacle_radius
        shape = (self.num_envs, count, cfg.obstacle_spawn_tries, 2)
        cand = torch.rand(shape, generator=self._generator, device=self.device)
        return rad + cand * (cfg.map_size - 2 * rad)

    def _record_path(self, departed: torch.Tensor | None = None) -> None:
        """Logs this step's discs: the active agents', and those that just left [B, N]."""
        present = self.active if departed is None else self.active | departed
        steps = self._host_steps
        if (steps == steps[0]).all():  # envs in step, as a rule: a slice instead of a scatter
            t = min(int(steps[0]), self.config.max_steps)
            self.path[:, t] = self.pos
            self.path_active[:, t] = present
            return
        t = self.step_count.clamp(max=self.config.max_steps)
        index = t[:, None, None].expand(-1, 1, self.n_agents)
        self.path.scatter_(1, index[..., None].expand(-1, 1, self.n_agents, 2), self.pos[:, None])
        self.path_active.scatter_(1, index, present[:, None])

    # ------------------------------------------------------------------ observation
    def _observe(self) -> torch.Tensor:
        """Each active agent's observation [B, N, D]; zeros for empty slots."""
        cfg = self.config
        b, n = self.num_envs, self.n_agents
        if self.backend == "numba":
            return self._observe_compiled()
        scale = cfg.map_size
        own = [
            self.pos / scale,
            self.vel / cfg.max_speed,
            ((cfg.lifetime - self.age) / cfg.lifetime).float()[..., None],
            ((cfg.max_steps - self.step_count) / cfg.max_steps)
            .float()[:, None, None]
            .expand(b, n, 1),
        ]
        trail = ((self.trail - self.pos[:, :, None]) / scale).flatten(2)
        pair = self.active[:, None, :] & self._not_self
        agents = self._nearest(
            self.pos[:, None] - self.pos[:, :, None],  # j relative to i, [B, N, N, 2]
            pair,
            cfg.observed_agents,
            extra=self.vel[:, None] - self.vel[:, :, None],
        )
        obstacles = self._nearest(
            self.obstacles[:, None] - self.pos[:, :, None],
            self.obstacle_active[:, None, :].expand(b, n, -1),
            cfg.observed_obstacles,
        )
        patch = self.raster.known_around(self.pos, self._patch_offsets).view(b, n, -1).float()
        obs = torch.cat([*own, trail, agents, obstacles, patch], -1)
        return obs * self.active[..., None]

    def _observe_compiled(self) -> torch.Tensor:
        out = torch.empty(self.num_envs, self.n_agents, self.config.observation_dim)
        kernels.observe(
            self.pos.numpy(),
            self.vel.numpy(),
            self.age.numpy(),
            self.step_count.numpy(),
            self.trail.contiguous().numpy(),
            self.active.numpy(),
            self.obstacles.numpy(),
            self.obstacle_active.numpy(),
            self.raster.bit_words(),
            self._patch_offsets.numpy(),
            self._view(),
            out.numpy(),
        )
        return out

    def _view(self) -> kernels.View:
        cfg, raster, f32 = self.config, self.raster, np.float32
        return kernels.View(
            scale=f32(cfg.map_size),
            max_speed=f32(cfg.max_speed),
            lifetime=cfg.lifetime,
            max_steps=cfg.max_steps,
            visual_range=f32(cfg.visual_range),
            k_agents=cfg.observed_agents,
            k_obstacles=cfg.observed_obstacles,
            x0=f32(raster.box[0]),
            y0=f32(raster.box[1]),
            cell_width=f32(raster.cell_width),
            cell_height=f32(raster.cell_height),
            g=raster.resolution,
            pad=raster.pad_rows,
            row_words=raster.row_words,
        )

    def _nearest(
        self, rel: torch.Tensor, valid: torch.Tensor, k: int, extra: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The k nearest entities within visual range, padded: [B, N, k * (2 [+2] + 1)]."""
        cfg = self.config
        b, n = rel.shape[:2]
        width = 3 + (0 if extra is None else 2)
        if k == 0:
            return rel.new_zeros(b, n, 0)
        dist = rel.norm(dim=-1)
        valid = valid & (dist <= cfg.visual_range)
        keyed = torch.where(valid, dist, math.inf)
        take = min(k, keyed.shape[-1])
        # Nearest first, ties in slot order (as the compiled kernel breaks them).
        order = keyed.sort(dim=-1, stable=True).indices[..., :take]  # [B, N, take]
        seen = valid.gather(-1, order)
        parts = [rel.gather(2, order[..., None].expand(-1, -1, -1, 2)) / cfg.visual_range]
        if extra is not None:
            parts.append(extra.gather(2, order[..., None].expand(-1, -1, -1, 2)) / cfg.max_speed)
        parts.append(seen[..., None].float())
        block = torch.cat(parts, -1) * seen[..., None]
        if take < k:
            block = torch.cat([block, block.new_zeros(b, n, k - take, width)], 2)
        return block.flatten(2)

    def _output(
        self,
        departed: torch.Tensor,
        team_gain: torch.Tensor,
        info_gain: torch.Tensor,
        reward: torch.Tensor | None,
        observation: torch.Tensor | None = None,
    ) -> TensorDict:
        b, n = self.num_envs, self.n_agents
        truncated = (self.step_count >= self.config.max_steps)[:, None]
        terminated = torch.zeros_like(truncated)
        agents = {
            "observation": self._observe() if observation is None else observation,
            "mask": self.active.clone(),
            "id": self.agent_id.clone(),
            "departed": departed,
            "info_gain": info_gain[..., None],
            "done": truncated[:, None].expand(b, n, 1).clone(),
            "terminated": terminated[:, None].expand(b, n, 1).clone(),
            "truncated": truncated[:, None].expand(b, n, 1).clone(),
        }
        if reward is not None:
            agents["reward"] = reward[..., None]
        out = TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(b, n), device=self.device),
                "done": truncated.clone(),
                "terminated": terminated,
                "truncated": truncated,
                "exploration_rate": self.raster.exploration_rate,
                "collisions": self.collisions.clone(),
                "obstacle_collisions": self.obstacle_collisions.clone(),
                "new_area": team_gain,
            },
            batch_size=(b,),
            device=self.device,
        )
        return out

    # ------------------------------------------------------------------ rendering
    def render(self, env_index: int = 0):
        """An RGB image [H, W, 3] uint8 of one environment; see ``mamecs.envs.rendering``."""
        from mamecs.envs.rendering import render_state

        return render_state(self, env_index)
