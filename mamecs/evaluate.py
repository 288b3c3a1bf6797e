"""Evaluation: greedy episodes of a policy on fresh seeds (``mamecs-eval``, the paper's Table 1).

``mamecs-eval checkpoint=RUN/checkpoints/last.pt episodes=1000 output=eval.json`` writes the
mean and std of ``exploration_rate``, ``collisions``, ``obstacle_collisions`` and ``reward``
over the episodes, and ``success_rate`` (no obstacle collision and exploration rate >= 0.9).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mamecs.allocator import tune_malloc
from mamecs.envs import ExplorationConfig, ExplorationEnv
from mamecs.envs.heuristics import run_episodes

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
SUMMARY_KEYS = ("exploration_rate", "collisions", "obstacle_collisions", "reward")


def summarize(per_episode: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Mean and std of each metric over episodes, and the success rate."""
    out: dict[str, Any] = {"episodes": int(per_episode["exploration_rate"].numel())}
    for key in SUMMARY_KEYS:
        values = per_episode[key].double()
        out[key] = {"mean": float(values.mean()), "std": float(values.std(unbiased=False))}
    out["success_rate"] = float(per_episode["success"].double().mean())
    return out


def evaluate_policy(
    actor,
    config: ExplorationConfig,
    episodes: int,
    seed: int,
    device: torch.device | str = "cpu",
    num_envs: int | None = None,
    backend: str = "auto",
) -> dict[str, float]:
    """Greedy (deterministic) episodes of ``actor``; flat means for logging.

    The evaluation env is built anew with its own ``seed``, so every evaluation of a run sees
    the same out-of-sample episodes and none of the training ones.
    """
    env = ExplorationEnv(
        config, num_envs=num_envs or min(episodes, 100), device=device, seed=seed, backend=backend
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        summary = summarize(run_episodes(env, actor, episodes))
    flat = {key: summary[key]["mean"] for key in SUMMARY_KEYS}
    flat["exploration_rate_std"] = summary["exploration_rate"]["std"]
    flat["success_rate"] = summary["success_rate"]
    return flat


def evaluate_checkpoint(
    checkpoint: str | Path,
    episodes: int = 1000,
    seed: int = 2_000_003,
    num_envs: int = 100,
    device: str = "cpu",
    backend: str = "auto",
) -> dict[str, Any]:
    """Loads a checkpoint safely and evaluates its greedy policy; the full summary."""
    from mamecs.builders import learner_from_checkpoint

    learner, config = learner_from_checkpoint(checkpoint, device=device)
    env = ExplorationEnv(
        config, num_envs=min(num_envs, episodes), device=device, seed=seed, backend=backend
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        summary = summarize(run_episodes(env, learner.actor, episodes))
    summary["checkpoint"] = str(checkpoint)
    summary["seed"] = seed
    return summary


@hydra.main(config_path=CONF_DIR, config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    args = OmegaConf.to_object(cfg)
    tune_malloc()
    summary = evaluate_checkpoint(
        args.checkpoint,
        args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        device=args.device,
        backend=args.backend,
    )
    text = json.dumps(summary, indent=2)
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(text + "\n")
    print(text)


def _register() -> None:
    from mamecs.configs import register_configs

    register_configs()


_register()

if __name__ == "__main__":
    main()
