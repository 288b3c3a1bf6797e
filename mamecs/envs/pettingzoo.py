"""The exploration task behind PettingZoo's Parallel API (one environment, named agents).

``ExplorationParallelEnv`` drives one ``ExplorationEnv`` with ``num_envs=1``: the simulation is
the batched core itself, so a PettingZoo episode and a TorchRL episode with the same seed and
the same actions are the same episode, number for number.

The core keeps agents in ``n_agents_max`` fixed slots; a slot freed by a departure is taken by
a later arrival (from the next step on). PettingZoo wants names instead, so an agent is named
``robot_<k>`` after ``("agents", "id")``, the order in which it arrived in its episode. The life
cycle maps onto PettingZoo's rules as follows:

* an agent that arrives during a step is in every dict that step returns, with reward 0.0
  (nobody acted for it), and in ``agents`` from then on;
* an agent whose battery ran out during a step gets ``terminations[name] = True``, that step's
  reward (earned before it left) and a zero observation (the core zeroes inactive slots), and
  leaves ``agents``; it never comes back, since ids are not reused within an episode;
* at the end of the episode (the core's ``truncated``) every agent still there gets
  ``truncations[name] = True`` and ``agents`` becomes ``[]``, and ``step`` refuses to go on
  until ``reset``.

``agents`` can also be empty before the end, when every agent has left and the arrival points
were blocked (e.g. ``lifetime < arrival_every``): PettingZoo reads that as the end, but the
core's episode goes on, so ``step({})`` is accepted until the core truncates and later waves
fill ``agents`` again.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import METRIC_KEYS, ExplorationEnv

AGENT_PREFIX = "robot_"


def agent_name(agent_id: int) -> str:
    """PettingZoo's name of the agent that arrived ``agent_id``-th in its episode."""
    return f"{AGENT_PREFIX}{agent_id}"


class ExplorationParallelEnv(ParallelEnv[str, np.ndarray, Any]):
    """Multi-robot exploration as a PettingZoo ``ParallelEnv``.

    Args:
        config: the task; ``ExplorationConfig()`` (16 agents at most) when None.
        render_mode: None or ``"rgb_array"`` (``render()`` then returns an [H, W, 3] uint8 image).
        **overrides: passed to ``ExplorationEnv``: keys of ``ExplorationConfig`` to replace in
            ``config``, and also the core's ``device`` or ``seed`` if given.

    Observations are float32 arrays of shape (``config.observation_dim``,); actions are an int
    in [0, 5) (stay, +x, -x, +y, -y) or a float32 force of shape (2,) in [-1, 1], after
    ``config.action_type``.
    """

    metadata = {
        "name": "mamecs_exploration_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        config: ExplorationConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._env = ExplorationEnv(config, num_envs=1, **overrides)
        self.config = cfg = self._env.config
        self.n_slots = cfg.n_agents_max

        self.possible_agents = [agent_name(k) for k in range(cfg.max_agents_per_episode)]
        self.agents: list[str] = []
        # One space object per agent, built once: PettingZoo requires observation_space(a) to
        # return the same object on every call (so that seeding a space sticks).
        self.observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (cfg.observation_dim,), np.float32)
            for a in self.possible_agents
        }
        if cfg.action_type == "discrete":
            self.action_spaces = {a: spaces.Discrete(cfg.n_actions) for a in self.possible_agents}
        else:
            self.action_spaces = {
                a: spaces.Box(-1.0, 1.0, (2,), np.float32) for a in self.possible_agents
            }
        # The global state: every slot's observation, zeros for empty slots, [N * D].
        self.state_space = spaces.Box(
            -np.inf, np.inf, (self.n_slots * cfg.observation_dim,), np.float32
        )

        self._slot_of: dict[str, int] = {}  # live agent -> its slot in the core
        self._obs = np.zeros((self.n_slots, cfg.observation_dim), np.float32)  # [N, D]
        self._episode_over = True

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Starts an episode; the same ``seed`` gives the same episode. ``options`` is unused.

        A ``seed`` also seeds every possible agent's action and observation space (each from
        the seed and its index): a caller can seed only the agents present now, and those who
        arrive later must sample reproducibly too.
        """
        if seed is not None:
            self._env.set_seed(int(seed))
            for k, agent in enumerate(self.possible_agents):
                seeds = np.random.SeedSequence([int(seed), k]).generate_state(2)
                self.action_spaces[agent].seed(int(seeds[0]))
                self.observation_spaces[agent].seed(int(seeds[1]))
        self._env.reset()
        self._episode_over = False
        obs, mask, ids = self._read_agents()
        self._obs = obs
        self._slot_of = {agent_name(int(ids[s])): int(s) for s in np.flatnonzero(mask)}
        self.agents = sorted(self._slot_of, key=self._arrival_index)
        metrics = self._metrics(new_area=0.0)
        observations = {a: obs[s] for a, s in self._slot_of.items()}
        infos = {a: {"slot": s, **metrics} for a, s in self._slot_of.items()}
        return observations, infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """One step of every live agent; a live agent missing from ``actions`` stays put.

        Returns (observations, rewards, terminations, truncations, infos), each keyed by the
        agents live before the step plus those that arrived during it.
        """
        if self._episode_over:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        unknown = [a for a in actions if a not in self._slot_of]
        if unknown:
            raise ValueError(
                f"actions given for agent(s) {unknown} that are not live; "
                f"live agents: {self.agents}"
            )
        # The core's state is read directly, without its output tensordict: that wrapping
        # costs a good part of a one-env step.
        core = self._env
        step = core._advance(self._action_tensor(actions))
        obs, mask, ids = self._read_agents(step.observation)
        departed = step.departed[0, :, 0].cpu().numpy()  # [N]
        reward = step.reward[0].cpu().numpy()  # [N]
        truncated = bool(core.step_count[0] >= self.config.max_steps)
        metrics = self._metrics(new_area=step.team_gain[0])
        zero_obs = np.zeros(self.config.observation_dim, np.float32)

        observations: dict[str, np.ndarray] = {}
        rewards: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        infos: dict[str, dict[str, Any]] = {}
        slot_of: dict[str, int] = {}
        # The agents that were live: each stays in its slot unless its battery ran out.
        for a, s in self._slot_of.items():
            gone = bool(departed[s])
            if not gone and not (mask[s] and agent_name(int(ids[s])) == a):
                raise RuntimeError(f"core env moved agent {a} out of slot {s} without a departure")
            # A departed agent's slot is zeroed or already holds a newcomer's observation.
            observations[a] = zero_obs.copy() if gone else obs[s]
            rewards[a] = float(reward[s])
            terminations[a] = gone
            truncations[a] = truncated
            infos[a] = {"slot": s, **metrics}
            if not gone:
                slot_of[a] = s
        # The agents that arrived during this step.
        for s in np.flatnonzero(mask):
            a = agent_name(int(ids[s]))
            if a in slot_of:
                continue
            if a in self._slot_of:  # departed above, so the slot's id must have changed
                raise RuntimeError(f"core env kept the id of departed agent {a} in slot {s}")
            observations[a] = obs[s]
            rewards[a] = 0.0
            terminations[a] = False
            truncations[a] = truncated
            infos[a] = {"slot": int(s), **metrics}
            slot_of[a] = int(s)

        self._obs = obs
        if truncated:
            self._episode_over = True
            slot_of = {}
        self._slot_of = slot_of
        self.agents = sorted(slot_of, key=self._arrival_index)
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """The current frame as an [H, W, 3] uint8 array in ``"rgb_array"`` mode, else None."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "You are calling render method without specifying any render mode. "
                'Pass render_mode="rgb_array" to ExplorationParallelEnv.'
            )
            return None
        return self._env.render(0)

    def state(self) -> np.ndarray:
        """Every slot's current observation, concatenated: [n_agents_max * observation_dim]."""
        return self._obs.reshape(-1).copy()

    def close(self) -> None:
        """Nothing to release: the core holds only tensors."""

    # ------------------------------------------------------------------ helpers
    @property
    def core(self) -> ExplorationEnv:
        """The wrapped batched environment (``num_envs=1``)."""
        return self._env

    @staticmethod
    def _arrival_index(name: str) -> int:
        """Sort key: PettingZoo's ``agents`` list in arrival order."""
        return int(name[len(AGENT_PREFIX) :])

    def _read_agents(
        self, observation: torch.Tensor | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The only env's observations [N, D] float32 (``observation`` [1, N, D] where the
        step computed them), mask [N] bool and ids [N] int64."""
        core = self._env
        if observation is None:
            observation = core._observe()
        obs = observation[0].detach().to("cpu", torch.float32).numpy()
        # Copies: on the CPU .numpy() would share memory with the core's state.
        return obs, core.active[0].cpu().numpy().copy(), core.agent_id[0].cpu().numpy().copy()

    def _metrics(self, new_area: float | torch.Tensor) -> dict[str, float]:
        """The episode metrics of the only env, as python floats (one transfer for all)."""
        core = self._env
        values = [core.raster.exploration_rate, core.collisions, core.obstacle_collisions]
        values = torch.stack([v[0].float() for v in values]).tolist()
        return dict(zip(METRIC_KEYS, [*values, float(new_area)], strict=True))

    def _action_tensor(self, actions: dict[str, Any]) -> torch.Tensor:
        """The core's ("agents", "action"): [1, N] int64 or [1, N, 2] float32, 0 where not given.

        Empty slots and live agents without an action get 0, i.e. "stay" or zero force.
        """
        cfg, dev = self.config, self._env.device
        slots = [self._slot_of[a] for a in actions]
        if cfg.action_type == "discrete":
            action = torch.zeros(1, self.n_slots, dtype=torch.int64)
            values = []
            for a, v in actions.items():
                arr = np.asarray(v)
                ok = arr.size == 1 and np.issubdtype(arr.dtype, np.integer)
                if not ok or (
                    cfg.validate_actions and not 0 <= int(arr.reshape(())) < cfg.n_actions
                ):
                    raise ValueError(
                        f"action of {a} must be an int in [0, {cfg.n_actions}), got {v!r}"
                    )
                values.append(int(arr.reshape(())))
            if slots:
                action[0, slots] = torch.tensor(values, dtype=torch.int64)
        else:
            action = torch.zeros(1, self.n_slots, 2, dtype=torch.float32)
            values = []
            for a, v in actions.items():
                arr = np.asarray(v, dtype=np.float32)
                ok = arr.size == 2 and not (cfg.validate_actions and not np.all(np.abs(arr) <= 1.0))
                if not ok:  # the last test also rejects NaN
                    raise ValueError(f"action of {a} must be 2 floats in [-1, 1], got {v!r}")
                values.append(arr.reshape(2))
            if slots:
                action[0, slots] = torch.from_numpy(np.stack(values))
        return action.to(dev)
