"""Scripted baselines on both presets: random actions and the greedy frontier explorer.

    python experiments/baselines.py                      # 200 episodes each, ~minutes on 1 core
    python experiments/baselines.py --episodes 32 --num-envs 32 --raster-resolution 128

Each (preset, policy) pair runs ``--episodes`` 60-step episodes, ``--num-envs`` at a time, from
the same env seed, so both policies meet the same initial maps. Prints a markdown table of the
end-of-episode metrics (mean ± std over episodes) and the wall times, and writes the same as
JSON (default ``experiments/results/baselines.json``) in the layout of ``mamecs-eval``'s
output: ``{"mean", "std"}`` per metric (std over episodes, not the sample estimate), and
``success_rate``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import torch

from mamecs.allocator import tune_malloc
from mamecs.configs import PRESETS
from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.heuristics import METRICS, FrontierPolicy, RandomPolicy, run_episodes
from mamecs.evaluate import summarize

try:
    from tqdm import tqdm
except ImportError:  # optional: plain prints instead
    tqdm = None

POLICIES = ("random", "frontier")
DEFAULT_JSON = Path(__file__).resolve().parent / "results" / "baselines.json"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200, help="episodes per preset and policy")
    parser.add_argument("--num-envs", type=int, default=200, help="environments run at once")
    parser.add_argument("--seed", type=int, default=0, help="env seed (the random policy's too)")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON, help="where to write results")
    parser.add_argument(
        "--raster-resolution", type=int, default=None, help="coverage cells per side (config's)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (0: torch's default). One is the default because the ops are "
        "many and small: on a shared or busy machine, two threads can run many times slower.",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--backend", default="auto", choices=["auto", "torch", "numba"], help="the env step's code"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.num_envs < 1:
        parser.error("--episodes and --num-envs must be >= 1")
    return args


def _mean_std(stat: dict, scale: float = 1.0, digits: int = 2) -> str:
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def markdown_table(rows: list[dict]) -> str:
    head = (
        "| preset | policy | episodes | exploration rate % | collisions | obstacle collisions "
        "| reward | success % | wall s |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['policy']} | {r['episodes']} "
            f"| {_mean_std(r['exploration_rate'], 100, 1)} | {_mean_std(r['collisions'])} "
            f"| {_mean_std(r['obstacle_collisions'])} | {_mean_std(r['reward'], digits=1)} "
            f"| {100 * r['success_rate']:.1f} | {r['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def run_pair(preset: str, policy_name: str, args: argparse.Namespace, progress) -> dict:
    """All episodes of one (preset, policy) pair, one batched rollout at a time."""
    overrides = {}
    if args.raster_resolution is not None:
        overrides["raster_resolution"] = args.raster_resolution
    config = getattr(ExplorationConfig, preset)(**overrides)
    num_envs = min(args.num_envs, args.episodes)
    env = ExplorationEnv(
        config, num_envs=num_envs, device=args.device, seed=args.seed, backend=args.backend
    )
    policy = RandomPolicy(env, seed=args.seed) if policy_name == "random" else FrontierPolicy(env)
    start = time.perf_counter()
    chunks: dict[str, list[torch.Tensor]] = {key: [] for key in METRICS}
    left = args.episodes
    for _ in range(math.ceil(args.episodes / num_envs)):
        metrics = run_episodes(env, policy, min(num_envs, left))
        left -= num_envs
        for key in METRICS:
            chunks[key].append(metrics[key])
        progress(preset, policy_name, args.episodes - max(left, 0))
    wall = time.perf_counter() - start
    merged = {key: torch.cat(value) for key, value in chunks.items()}
    # The same statistics as mamecs-eval's: {mean, std} per metric, episodes, success_rate.
    return {
        "preset": preset,
        "policy": policy_name,
        "num_envs": num_envs,
        "wall_s": wall,
        **summarize(merged),
    }


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    tune_malloc()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    pairs = [(preset, policy) for preset in PRESETS for policy in POLICIES]
    total = len(pairs) * args.episodes
    bar = tqdm(total=total, unit="episode") if tqdm is not None else None
    done_before: dict[tuple[str, str], int] = {}

    def progress(preset: str, policy: str, done: int) -> None:
        step = done - done_before.get((preset, policy), 0)
        done_before[(preset, policy)] = done
        if bar is not None:
            bar.set_description(f"{preset} {policy}")
            bar.update(step)
        else:
            print(f"{preset} {policy}: {done}/{args.episodes} episodes", flush=True)

    start = time.perf_counter()
    rows = [run_pair(preset, policy, args, progress) for preset, policy in pairs]
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()

    print()
    print(markdown_table(rows))
    print(f"\nwall time: {wall:.1f} s ({torch.get_num_threads()} torch thread(s), {args.device})")
    result = {
        "rows": rows,
        "wall_s": wall,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "success_rule": "no obstacle collision and exploration_rate >= 0.9 at the end",
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
