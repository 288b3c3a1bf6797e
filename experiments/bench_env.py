"""Stepping speed of ExplorationEnv against VMAS dispersion and MPE2 simple_spread, one run.

    python experiments/bench_env.py            # the full table (a few minutes on 2 cores)
    python experiments/bench_env.py --quick    # small sizes and short windows, for a smoke run

What is timed, for every simulator alike: windows of ``--steps`` (default 60, one whole episode)
env steps with uniformly random discrete actions, each window starting with the simulator's
reset, which is timed too. Drawing the random actions is timed as well. A short untimed warm-up
(reset and 3 steps) comes first. No window runs past the 60-step episode, so no simulator needs
an auto-reset. Time is ``time.perf_counter`` around each window (after a CUDA synchronize on a
GPU).

The simulators compared with each other (ours and VMAS at one size; MPE2 and our adapter at one
agent count) are timed together, in ``--rounds`` (default 3) alternating rounds of at least
``--min-seconds`` (default 1 s) and one whole window each, and each reports its fastest window:
on a machine whose speed drifts from second to second, as a shared VM's does, that keeps a slow
spell from landing on one side of a ratio only.

* ours: ``ExplorationEnv`` through TorchRL's public ``env.step(td)`` (spec and done-key handling
  and the default action validation included), explore4 preset for 4 agents, explore16 for 16.
  An env-step is one environment advanced one step; agent-steps count the agents that acted,
  i.e. the active slots. With explore16 the team grows from 4 agents by arrival waves, so the
  "episode" rows report active-agent-steps, and an "after step 24" variant times steps 25-60
  only (reset and the first 24 steps untimed), when the arrival waves are over. Arrivals at an
  occupied arrival point are dropped, so even then fewer than 16 slots are active on average
  (the "mean active" column). The torch step is dense over all slots, active or not, so its
  cost does not depend on how many are active; the compiled one skips empty slots.
  Both implementations of the step are timed (``--backends``): "ours (numba)", the compiled
  per-environment loops that ``backend="auto"`` picks on a CPU, and "ours (torch)", the
  whole-tensor torch ops that run on any device.
* VMAS ``dispersion`` (N agents, N food, no collisions), batched over ``num_envs`` on the same
  device; its discrete action space is Discrete(9) per agent (3 x 3 with diagonals), read from
  ``env.action_space``. VMAS loops over agents (and here food) in Python at every step.
* MPE2 ``simple_spread`` (N agents, N landmarks, ``max_cycles=60``; ``simple_spread_v4`` from
  mpe2 1.2 on, ``simple_spread_v3`` before), PettingZoo parallel API, one env, actions from
  ``action_space(agent).sample()``. MPE2 is not batched: its number is a single-env loop, and
  the 64 / 1024 comparisons reuse it (a Python loop over K copies costs K times as much per
  batched step, at the same env-steps/s).
* adapter: our PettingZoo ``ExplorationParallelEnv`` (one env, on the CPU, dict API, actions
  from its action spaces) against the same MPE2 numbers.

Every ratio is between numbers of this run. torch uses as many threads as there are cores.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from machine import cpu_model, version

from mamecs.allocator import tune_malloc
from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.pettingzoo import ExplorationParallelEnv

AGENTS = (4, 16)
EPISODE = 60  # the exploration episode; MPE2 runs with max_cycles = EPISODE
WARMUP_STEPS = 3
# mpe2 1.2 renamed the module simple_spread_v4 (its new options default to v3's task).
SIMPLE_SPREAD_VERSIONS = ("simple_spread_v4", "simple_spread_v3")

# A window runs that many env steps and returns (steps done, agent-steps done over all envs).
Window = Callable[[int], tuple[int, int]]


@dataclass
class Timing:
    steps: int  # batched steps timed
    agent_steps: int  # agents that acted, summed over steps and envs
    seconds: float
    num_envs: int

    @property
    def env_steps_per_s(self) -> float:
        return self.steps * self.num_envs / self.seconds

    @property
    def agent_steps_per_s(self) -> float:
        return self.agent_steps / self.seconds

    @property
    def mean_agents(self) -> float:
        return self.agent_steps / (self.steps * self.num_envs)


@dataclass
class Row:
    simulator: str
    variant: str
    n_agents: int  # agent slots
    num_envs: int
    timing: Timing | None  # None: skipped, see note
    note: str = ""


@dataclass
class Contender:
    """One simulator set up for timing: ``window(n)`` runs n steps, ``setup()`` runs untimed
    before each window."""

    simulator: str
    variant: str
    n_agents: int
    num_envs: int
    n_steps: int
    window: Window
    setup: Callable[[], None] | None = None
    note: str = ""


def time_together(contenders: list[Contender], min_seconds: float, rounds: int) -> list[Row]:
    """Times the contenders in alternating rounds; each Row holds its fastest window."""
    for c in contenders:
        if c.setup is not None:
            c.setup()
        c.window(min(WARMUP_STEPS, c.n_steps))
    best: dict[int, Timing] = {}
    for _ in range(rounds):
        for k, c in enumerate(contenders):
            spent = 0.0
            while spent == 0.0 or spent < min_seconds / rounds:
                if c.setup is not None:
                    c.setup()
                start = time.perf_counter()
                steps, acted = c.window(c.n_steps)
                seconds = time.perf_counter() - start
                spent += seconds
                timing = Timing(steps, acted, seconds, c.num_envs)
                if k not in best or timing.env_steps_per_s > best[k].env_steps_per_s:
                    best[k] = timing
    return [
        Row(c.simulator, c.variant, c.n_agents, c.num_envs, best[k], c.note)
        for k, c in enumerate(contenders)
    ]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ---------------------------------------------------------------------- simulators
def ours(
    n_agents: int, num_envs: int, device: torch.device, n_steps: int, backend: str
) -> list[Contender]:
    """ExplorationEnv: the whole-episode window, and for explore16 also steps after arrivals."""
    config = ExplorationConfig.explore4() if n_agents == 4 else ExplorationConfig.explore16()
    env = ExplorationEnv(config, num_envs=num_envs, device=device, seed=0, backend=backend)
    name = f"ours ({backend})"
    gen = torch.Generator(device=env.device).manual_seed(0)
    shape = (num_envs, env.n_agents)
    state = {"td": env.reset()}

    def run(n: int) -> tuple[int, int]:
        td = state["td"]
        acting = torch.zeros((), dtype=torch.int64, device=env.device)
        for _ in range(n):
            action = torch.randint(0, config.n_actions, shape, generator=gen, device=env.device)
            td.set(("agents", "action"), action)
            acting += env.active.sum()  # the agents acting in this step
            env.step(td)
        return n, int(acting)  # .item() synchronizes

    def episode(n: int) -> tuple[int, int]:
        state["td"] = env.reset()
        return run(n)

    contenders = [Contender(name, "episode", n_agents, num_envs, n_steps, episode)]
    waves = math.ceil((config.n_agents_max - config.n_agents_initial) / config.arrivals_per_wave)
    filled = waves * config.arrival_every  # the step of the last arrival wave (24 for explore16)
    if 0 < filled < EPISODE:

        def fast_forward() -> None:
            state["td"] = env.reset()
            run(filled)

        steps = min(n_steps, EPISODE - filled)
        variant = f"after step {filled}"
        contenders.append(
            Contender(name, variant, n_agents, num_envs, steps, run, setup=fast_forward)
        )
    return contenders


def vmas_dispersion(
    n_agents: int, num_envs: int, device: torch.device, n_steps: int
) -> Contender | Row:
    """VMAS dispersion, batched, random discrete actions for each agent of the agent list."""
    try:
        import vmas
    except ImportError as error:
        return Row("VMAS dispersion", "episode", n_agents, num_envs, None, f"skipped: {error}")
    env = vmas.make_env(
        "dispersion",
        num_envs=num_envs,
        device=device,
        continuous_actions=False,
        seed=0,
        n_agents=n_agents,
    )
    sizes = [space.n for space in env.action_space.spaces]  # Discrete(9), not 5
    gen = torch.Generator(device=device).manual_seed(0)

    def episode(n: int) -> tuple[int, int]:
        env.reset()
        for _ in range(n):
            env.step(
                [torch.randint(0, k, (num_envs,), generator=gen, device=device) for k in sizes]
            )
        sync(device)
        return n, n * num_envs * n_agents  # every agent acts at every step

    return Contender("VMAS dispersion", "episode", n_agents, num_envs, n_steps, episode)


def run_pettingzoo(env, n: int) -> tuple[int, int]:
    """Reset and up to ``n`` steps of a PettingZoo parallel env, actions from its spaces."""
    env.reset()
    steps = acted = 0
    for _ in range(n):
        if not env.agents:  # the episode is over
            break
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        env.step(actions)
        steps += 1
        acted += len(actions)
    return steps, acted


def pettingzoo_contender(name: str, env, n_agents: int, n_steps: int, note: str) -> Contender:
    """A one-env PettingZoo parallel env, seeded, stepped with actions from its spaces."""
    env.reset(seed=0)
    for k, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(k)
    window = functools.partial(run_pettingzoo, env)
    return Contender(name, "episode", n_agents, 1, n_steps, window, note=note)


def mpe2_simple_spread(n_agents: int, n_steps: int) -> Contender | Row:
    """MPE2 simple_spread, one env (MPE2 is not batched)."""
    try:
        import mpe2
    except ImportError as error:
        return Row("MPE2 simple_spread", "episode", n_agents, 1, None, f"skipped: {error}")
    for name in SIMPLE_SPREAD_VERSIONS:
        try:
            simple_spread = importlib.import_module(f"mpe2.{name}")
            break
        except ImportError:
            continue
    else:
        note = f"skipped: mpe2 {mpe2.__version__} has none of {SIMPLE_SPREAD_VERSIONS}"
        return Row("MPE2 simple_spread", "episode", n_agents, 1, None, note)
    env = simple_spread.parallel_env(N=n_agents, max_cycles=EPISODE, continuous_actions=False)
    note = f"single env, {name} of mpe2 {mpe2.__version__}"
    return pettingzoo_contender("MPE2 simple_spread", env, n_agents, n_steps, note)


def adapter(n_agents: int, n_steps: int) -> Contender | Row:
    """Our PettingZoo adapter, one env on the CPU."""
    config = ExplorationConfig.explore4() if n_agents == 4 else ExplorationConfig.explore16()
    env = ExplorationParallelEnv(config, seed=0)
    return pettingzoo_contender("ours PettingZoo", env, n_agents, n_steps, "single env, CPU")


# ---------------------------------------------------------------------- report
def fmt(x: float) -> str:
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def ratio(a: Timing | None, b: Timing | None, agents: bool = False) -> str:
    if a is None or b is None:
        return "-"
    if agents:
        return f"{a.agent_steps_per_s / b.agent_steps_per_s:.2f}x"
    return f"{a.env_steps_per_s / b.env_steps_per_s:.2f}x"


def speed(t: Timing | None, agents: bool = False) -> str:
    if t is None:
        return "-"
    return fmt(t.agent_steps_per_s if agents else t.env_steps_per_s)


def print_all(rows: list[Row]) -> None:
    print("\n## Fastest windows (each starts with a timed reset unless the variant says not)")
    print(
        "| simulator | variant | agent slots | mean active | num_envs | env-steps/s "
        "| agent-steps/s | window steps | window s | note |"
    )
    print("|---" * 10 + "|")
    for r in rows:
        t = r.timing
        if t is None:
            cells = [r.simulator, r.variant, r.n_agents, "-", r.num_envs, *"----", r.note]
            print("| " + " | ".join(map(str, cells)) + " |")
            continue
        print(
            f"| {r.simulator} | {r.variant} | {r.n_agents} | {t.mean_agents:.2f} | {r.num_envs} "
            f"| {fmt(t.env_steps_per_s)} | {fmt(t.agent_steps_per_s)} | {t.steps} "
            f"| {t.seconds:.2f} | {r.note} |"
        )


def print_ratios(ours: list[Row], vmas: dict, mpe2: dict) -> None:
    print("\n## Ours against VMAS dispersion (same num_envs) and MPE2 simple_spread (single env †)")
    print(
        "| agents | num_envs | ours | variant | ours env-steps/s | VMAS env-steps/s "
        "| MPE2 env-steps/s † | ours/VMAS env | ours/VMAS agent | ours/MPE2 env "
        "| ours/MPE2 agent |"
    )
    print("|---" * 11 + "|")
    for r in ours:
        v, m = vmas.get((r.n_agents, r.num_envs)), mpe2.get(r.n_agents)
        print(
            f"| {r.n_agents} | {r.num_envs} | {r.simulator} | {r.variant} | {speed(r.timing)} "
            f"| {speed(v)} "
            f"| {speed(m)} | {ratio(r.timing, v)} | {ratio(r.timing, v, agents=True)} "
            f"| {ratio(r.timing, m)} | {ratio(r.timing, m, agents=True)} |"
        )
    print(
        "\n† MPE2 is not batched: its figure is one env stepped in a Python loop, used as is for "
        "every num_envs. Agent ratios compare our active-agent-steps with all N agents of the "
        "others."
    )


def print_adapter(adapter: dict, mpe2: dict) -> None:
    print("\n## Our PettingZoo adapter against MPE2 simple_spread (both one env, dict API)")
    print(
        "| agents | adapter env-steps/s | MPE2 env-steps/s | adapter/MPE2 env "
        "| adapter agent-steps/s | MPE2 agent-steps/s | adapter/MPE2 agent |"
    )
    print("|---" * 7 + "|")
    for n in AGENTS:
        a, m = adapter.get(n), mpe2.get(n)
        print(
            f"| {n} | {speed(a)} | {speed(m)} | {ratio(a, m)} | {speed(a, agents=True)} "
            f"| {speed(m, agents=True)} | {ratio(a, m, agents=True)} |"
        )


def machine_line(device: torch.device, cores: int) -> str:
    gpu = f", GPU {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    packages = ("torchrl", "tensordict", "vmas", "mpe2", "pettingzoo")
    return (
        f"machine: {cpu_model()}, {cores} cores, torch "
        f"{torch.__version__} with {torch.get_num_threads()} threads (set to the core count), "
        f"python {platform.python_version()}, numpy {np.__version__}, "
        + ", ".join(f"{p} {version(p)}" for p in packages)
        + f"; device {device}{gpu}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="num_envs 1 and 64, 10-step windows")
    parser.add_argument(
        "--steps", type=int, default=None, help=f"env steps per timed window, 1-{EPISODE}"
    )
    parser.add_argument("--device", default="cpu", help="device of ours and VMAS (cpu, cuda)")
    parser.add_argument(
        "--min-seconds", type=float, default=None, help="timed per simulator and configuration"
    )
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of timing")
    parser.add_argument("--num-envs", type=int, nargs="+", default=None, help="batch sizes")
    parser.add_argument(
        "--backends",
        nargs="+",
        default=None,
        choices=["numba", "torch"],
        help="our step's implementations to time (default: both on a CPU, torch on a GPU)",
    )
    args = parser.parse_args()
    tune_malloc()  # process-wide: every contender gets it alike
    n_steps = args.steps or (10 if args.quick else EPISODE)
    if not 1 <= n_steps <= EPISODE:
        parser.error(f"--steps must be in [1, {EPISODE}], got {n_steps}")
    min_seconds = args.min_seconds if args.min_seconds is not None else (0.2 if args.quick else 1.0)
    sizes = args.num_envs or ([1, 64] if args.quick else [1, 64, 1024])
    device = torch.device(args.device)
    backends = args.backends or (["numba", "torch"] if device.type == "cpu" else ["torch"])

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    torch.set_num_threads(cores)
    print(machine_line(device, cores))
    print(
        f"windows of {n_steps} steps (reset included); each simulator's fastest window of "
        f"{args.rounds} alternating rounds, >= {min_seconds} s in all per configuration"
    )

    def progress(text: str) -> None:
        print(f"... {text}", file=sys.stderr, flush=True)

    def timed(contenders: list[Contender | Row]) -> list[Row]:
        ready = [c for c in contenders if isinstance(c, Contender)]
        rows = iter(time_together(ready, min_seconds, args.rounds))
        return [next(rows) if isinstance(c, Contender) else c for c in contenders]

    ours_rows, vmas_rows, mpe2_rows, adapter_rows = [], [], [], []
    for n_agents in AGENTS:
        for num_envs in sizes:
            progress(f"ours and VMAS, {n_agents} agents, {num_envs} envs")
            mine = [c for b in backends for c in ours(n_agents, num_envs, device, n_steps, b)]
            *mine, theirs = timed([*mine, vmas_dispersion(n_agents, num_envs, device, n_steps)])
            ours_rows += mine
            vmas_rows.append(theirs)
        progress(f"MPE2 and adapter, {n_agents} agents")
        theirs, mine = timed([mpe2_simple_spread(n_agents, n_steps), adapter(n_agents, n_steps)])
        mpe2_rows.append(theirs)
        adapter_rows.append(mine)

    print_all(ours_rows + vmas_rows + mpe2_rows + adapter_rows)
    vmas = {(r.n_agents, r.num_envs): r.timing for r in vmas_rows}
    mpe2 = {r.n_agents: r.timing for r in mpe2_rows}
    print_ratios(ours_rows, vmas, mpe2)
    print_adapter({r.n_agents: r.timing for r in adapter_rows}, mpe2)


if __name__ == "__main__":
    main()
