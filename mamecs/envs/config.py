"""Every number of the exploration task, with the defaults of SPEC §1 (paper §3.4-3.6, §4.1).

Where the paper is silent or reads two ways, the choice made here is the default and the other
reading is a value of the same key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from mamecs.envs.coverage import MAX_RADIUS_CELLS

ACTION_TYPES = ("discrete", "continuous")
OVERLAP_MODES = ("explored", "agents")
# Discrete actions, as in MPE: stay, +x, -x, +y, -y.
DISCRETE_DIRECTIONS = ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
N_ARRIVAL_POINTS = 4


@dataclass(frozen=True)
class ExplorationConfig:
    """The exploration task. Lengths are in map units, the map being [0, map_size]^2."""

    # --- map and bodies
    map_size: float = 1.0
    exploration_radius: float = 0.04  # r: each agent explores the disc of radius r each step
    body_radius: float = 0.04  # collision disc of an agent
    obstacle_radius: float = 0.04  # "the same size as an agent"
    arrival_inset: float = 2.0  # arrival points: the corners, inset by this many r

    # --- agents: 4 at start, 2 more every 4 steps, at most n_agents_max, 60-step battery
    n_agents_initial: int = 4
    n_agents_max: int = 16
    arrival_every: int = 4
    arrivals_per_wave: int = 2
    lifetime: int = 60
    max_steps: int = 60

    # --- obstacles: 4 at start, then n every m steps, (m, n) chosen by training progress
    n_obstacles_initial: int = 4
    obstacle_schedule: tuple[tuple[int, int], ...] = ((20, 4), (10, 2), (5, 1))
    progress: float = 0.0  # in [0, 1]; the trainer moves it along the schedule
    obstacle_spawn_tries: int = 16  # candidate positions per obstacle (never on an agent)

    # --- MPE physics
    action_type: str = "discrete"
    dt: float = 0.1
    damping: float = 0.25
    mass: float = 1.0
    force_scale: float = 5.0  # MPE's sensitivity: force of a full action
    max_step_length: float = 1.5  # speed cap, in r per step
    contact_force: float = 100.0  # MPE's soft contact between bodies; 0 turns it off
    contact_margin: float = 1e-3
    # Contact forces vanish past this many margins beyond touching: MPE's softplus is there
    # below e^-15 (3e-7) of its value at touch, a move far under float32's resolution.
    contact_cutoff: float = 15.0

    # --- reward R = info_gain + C * r_coll + F(S_inter)
    info_gain_scale: float = 1.0  # info gain is in units of one disc area pi r^2, times this
    collision_reward: float = -10.0
    coverage_r1: float = 2.0
    coverage_r2: float = 3.0
    coverage_r3: float = -3.0
    overlap_with: str = "explored"  # S_inter against the explored region, or "agents"

    # --- observation
    trajectory_length: int = 4  # own last k positions
    observed_agents: int = 4  # K nearest agents within visual range
    observed_obstacles: int = 4  # K nearest obstacles within visual range
    visual_range: float = 0.3
    patch_size: int = 9  # egocentric explored-map patch, patch_size x patch_size samples
    patch_extent: float = 0.2  # half-width of that patch

    # --- simulation
    raster_resolution: int = 256  # coverage cells per side; see experiments/bench_geometry.py
    validate_actions: bool = True  # check shape, dtype and range of every action

    # ------------------------------------------------------------------ presets
    @classmethod
    def explore4(cls, **overrides: Any) -> ExplorationConfig:
        """The paper's Table 1 and Fig. 4: at most 4 agents."""
        return cls.from_overrides(n_agents_max=4, **overrides)

    @classmethod
    def explore16(cls, **overrides: Any) -> ExplorationConfig:
        """The paper's Fig. 5: arrivals up to 16 agents."""
        return cls.from_overrides(n_agents_max=16, **overrides)

    @classmethod
    def from_overrides(cls, base: ExplorationConfig | None = None, **overrides: Any):
        """``base`` (or the defaults) with some keys replaced; an unknown key is an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown ExplorationConfig key(s) {unknown}; known: {sorted(known)}")
        if "obstacle_schedule" in overrides:
            overrides["obstacle_schedule"] = tuple(tuple(p) for p in overrides["obstacle_schedule"])
        return dataclasses.replace(base or cls(), **overrides)

    # ------------------------------------------------------------------ derived values
    @property
    def max_speed(self) -> float:
        return self.max_step_length * self.exploration_radius / self.dt

    @property
    def disc_area(self) -> float:
        return math.pi * self.exploration_radius**2

    @property
    def n_actions(self) -> int:
        return len(DISCRETE_DIRECTIONS) if self.action_type == "discrete" else 2

    @property
    def obstacle_capacity(self) -> int:
        """Obstacle slots: the initial ones plus the most that any schedule stage can add."""
        spawns = max(n * ((self.max_steps - 1) // m) for m, n in self.obstacle_schedule)
        return self.n_obstacles_initial + spawns

    @property
    def max_agents_per_episode(self) -> int:
        """Upper bound on the agents that ever enter one episode (PettingZoo's names)."""
        waves = (self.max_steps - 1) // self.arrival_every
        return self.n_agents_initial + self.arrivals_per_wave * waves

    @property
    def observation_dim(self) -> int:
        own = 2 + 2 + 1 + 1  # position, velocity, battery left, episode left
        return (
            own
            + 2 * self.trajectory_length
            + 5 * self.observed_agents  # relative position, relative velocity, present
            + 3 * self.observed_obstacles  # relative position, present
            + self.patch_size**2
        )

    def obstacle_stage(self, progress: float | None = None) -> tuple[int, int]:
        """The (m, n) of the curriculum at this training progress."""
        p = self.progress if progress is None else progress
        stage = min(int(p * len(self.obstacle_schedule)), len(self.obstacle_schedule) - 1)
        return self.obstacle_schedule[stage]

    def arrival_points(self) -> list[tuple[float, float]]:
        inset = self.arrival_inset * self.exploration_radius
        far = self.map_size - inset
        return [(inset, inset), (far, inset), (inset, far), (far, far)]

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        def need(ok: bool, key: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"ExplorationConfig.{key}={getattr(self, key)!r}: {rule}")

        def positive(key: str) -> None:
            value = getattr(self, key)
            need(
                isinstance(value, int | float) and math.isfinite(value) and value > 0,
                key,
                "must be > 0",
            )

        for key in (
            "map_size", "exploration_radius", "body_radius", "obstacle_radius", "dt", "mass",
            "force_scale", "max_step_length", "visual_range", "patch_extent", "contact_margin",
            "contact_cutoff",
        ):  # fmt: skip
            positive(key)
        for key in (
            "n_agents_initial", "n_agents_max", "arrival_every", "lifetime", "max_steps",
            "trajectory_length", "patch_size", "raster_resolution", "obstacle_spawn_tries",
        ):  # fmt: skip
            need(
                isinstance(getattr(self, key), int) and getattr(self, key) >= 1,
                key,
                "must be an int >= 1",
            )
        for key in (
            "arrivals_per_wave",
            "n_obstacles_initial",
            "observed_agents",
            "observed_obstacles",
        ):
            need(
                isinstance(getattr(self, key), int) and getattr(self, key) >= 0,
                key,
                "must be an int >= 0",
            )
        need(0.0 <= self.damping < 1.0, "damping", "must be in [0, 1)")
        need(self.contact_force >= 0.0, "contact_force", "must be >= 0")
        need(self.info_gain_scale >= 0.0, "info_gain_scale", "must be >= 0")
        need(self.n_agents_max <= 254, "n_agents_max", "must be <= 254 (raster claim counter)")
        need(
            self.n_agents_initial <= min(self.n_agents_max, N_ARRIVAL_POINTS),
            "n_agents_initial",
            f"must be <= n_agents_max and <= {N_ARRIVAL_POINTS} (one per arrival point)",
        )
        need(self.arrivals_per_wave <= N_ARRIVAL_POINTS, "arrivals_per_wave", "must be <= 4")
        need(self.action_type in ACTION_TYPES, "action_type", f"must be one of {ACTION_TYPES}")
        need(self.overlap_with in OVERLAP_MODES, "overlap_with", f"must be one of {OVERLAP_MODES}")
        need(0.0 <= self.progress <= 1.0, "progress", "must be in [0, 1]")
        need(self.patch_size % 2 == 1, "patch_size", "must be odd, so the agent is its center")
        disc_cells = max(self.exploration_radius, self.obstacle_radius) / self.map_size
        need(
            math.ceil(disc_cells * self.raster_resolution) <= MAX_RADIUS_CELLS,
            "raster_resolution",
            f"must keep a disc's radius within {MAX_RADIUS_CELLS} raster cells (its row window)",
        )
        need(
            len(self.obstacle_schedule) > 0
            and all(
                len(p) == 2 and int(p[0]) >= 1 and int(p[1]) >= 0 for p in self.obstacle_schedule
            ),
            "obstacle_schedule",
            "must be a non-empty sequence of (m >= 1, n >= 0) pairs",
        )
        need(
            self.coverage_r3 < self.coverage_r2 and self.coverage_r1 < self.coverage_r2,
            "coverage_r2",
            "F peaks at r2: need r1 < r2 and r3 < r2",
        )
        inset = self.arrival_inset * self.exploration_radius
        need(
            self.body_radius <= inset <= self.map_size / 2,
            "arrival_inset",
            "arrival points must keep an agent's body inside the map",
        )
        need(
            2 * max(self.body_radius, self.obstacle_radius) < self.map_size,
            "map_size",
            "must be wider than a body",
        )
