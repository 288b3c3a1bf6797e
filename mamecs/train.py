"""Train MAMECS: ``mamecs-train`` / ``python -m mamecs.train`` / ``make train``.

The loop, in one screen (CleanRL style): collect a batch with TorchRL's ``Collector`` ->
extend the replay buffer -> ``updates_per_batch`` SAC updates -> log -> evaluate ->
checkpoint. Everything else sits behind the builders in ``mamecs.builders``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from mamecs.allocator import tune_malloc
from mamecs.builders import build_learner, build_training_env
from mamecs.checkpoint import check_compatible, load_checkpoint, save_checkpoint
from mamecs.configs import TrainConfig, register_configs
from mamecs.envs import kernels
from mamecs.evaluate import evaluate_policy
from mamecs.metrics_log import MetricsLog

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the run saved a checkpoint before stopping."""


def metric_columns(n_heads: int, n_agents: int) -> list[str]:
    """The stable columns of ``metrics.csv``: one name per concept, as in the code."""
    columns = [
        "frames", "batches", "updates", "minutes", "frames_per_s", "progress",
        "train/exploration_rate", "train/collisions", "train/reward",
        "loss_critic", "loss_actor", "loss_alpha", "entropy", "alpha", "q_mean",
        "eval/exploration_rate", "eval/exploration_rate_std", "eval/collisions",
        "eval/obstacle_collisions", "eval/reward", "eval/success_rate",
    ]  # fmt: skip
    columns += [f"attention_entropy/head{h}" for h in range(n_heads)]
    columns += [
        f"attention_entropy/head{h}/agent{i}" for h in range(n_heads) for i in range(n_agents)
    ]
    return columns


def train(cfg: TrainConfig, run_dir: str | Path) -> dict[str, Any]:
    """Runs (or resumes) one training run in ``run_dir``; returns the last eval metrics."""
    run_dir = Path(cfg.resume) if cfg.resume else Path(run_dir)
    plain_cfg = dataclasses.asdict(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
        kernels.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)

    env = build_training_env(cfg.env, seed=cfg.seed, device=device)
    learner = build_learner(env, cfg.policy, cfg.critic, cfg.algorithm, device=device)
    loss, actor = learner.loss, learner.actor
    target_update = SoftUpdate(loss, tau=cfg.algorithm.tau)
    optim_actor = torch.optim.Adam(learner.actor_parameters, lr=cfg.algorithm.lr_actor)
    optim_critic = torch.optim.Adam(learner.critic_parameters, lr=cfg.algorithm.lr_critic)
    optim_alpha = (
        torch.optim.Adam([loss.log_alpha], lr=cfg.algorithm.lr_actor)
        if cfg.algorithm.auto_alpha
        else None
    )

    frames, batches, updates = 0, 0, 0
    checkpoint_path = run_dir / "checkpoints" / "last.pt"
    if cfg.resume:
        state = load_checkpoint(checkpoint_path, map_location=device)
        check_compatible(state["config"], plain_cfg)
        loss.load_state_dict(state["loss"])
        optim_actor.load_state_dict(state["optim_actor"])
        optim_critic.load_state_dict(state["optim_critic"])
        if optim_alpha is not None and "optim_alpha" in state:
            optim_alpha.load_state_dict(state["optim_alpha"])
        frames, batches, updates = (
            int(state["frames"]),
            int(state["batches"]),
            int(state["updates"]),
        )
        torch.set_rng_state(state["rng_torch"])
        env.set_seed(int(state["env_seed"]))

    def save(name: str = "last.pt") -> Path:
        payload = {
            "loss": loss.state_dict(),
            "optim_actor": optim_actor.state_dict(),
            "optim_critic": optim_critic.state_dict(),
            "frames": frames,
            "batches": batches,
            "updates": updates,
            "rng_torch": torch.get_rng_state(),
            # The env's next seed is drawn from the run's RNG, so a resumed run continues
            # with fresh episodes rather than repeating the first ones.
            "env_seed": int(torch.randint(0, 2**31 - 1, ()).item()),
        }
        if optim_alpha is not None:
            payload["optim_alpha"] = optim_alpha.state_dict()
        return save_checkpoint(run_dir / "checkpoints" / name, payload, plain_cfg)

    remaining = cfg.total_frames - frames
    if remaining <= 0:
        return {}
    collector = Collector(
        env,
        actor,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=remaining,
        init_random_frames=max(cfg.algorithm.warmup_frames - frames, 0),
        device=device,
        auto_register_policy_transforms=False,  # the policy is stateless: no InitTracker
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(cfg.algorithm.buffer_size, device=device),
        sampler=RandomSampler(),
        batch_size=cfg.algorithm.batch_size,
    )
    n_heads, n_agents = cfg.critic.n_heads, env.n_agents
    log = MetricsLog(run_dir, metric_columns(n_heads, n_agents), _wandb_run(cfg, run_dir))
    start, first_frames, last_eval = time.perf_counter(), frames, {}
    next_eval = (frames // cfg.evaluation.interval_frames + 1) * cfg.evaluation.interval_frames
    next_save = (frames // cfg.checkpoint.interval_frames + 1) * cfg.checkpoint.interval_frames
    bar = tqdm(total=cfg.total_frames, initial=frames, unit="frames", dynamic_ncols=True)
    train_stats: dict[str, float] = {}
    loss_stats: dict[str, float] = {}
    for batch in collector:
        # --- collect
        frames += batch.numel()
        batches += 1
        progress = min(frames / cfg.total_frames, 1.0)
        env.set_progress(progress)  # the obstacle curriculum follows training progress
        buffer.extend(batch.reshape(-1))
        train_stats = _episode_stats(batch) or train_stats

        # --- update
        if len(buffer) >= max(cfg.algorithm.batch_size, cfg.algorithm.warmup_frames):
            for _ in range(cfg.algorithm.updates_per_batch):
                sample = buffer.sample().to(device)
                terms = loss(sample)
                _stop_if_diverged(terms, updates, save)
                optimise(
                    terms,
                    [optim for optim in (optim_critic, optim_actor, optim_alpha) if optim],
                    [learner.critic_parameters, learner.actor_parameters],
                    cfg.algorithm.max_grad_norm,
                )
                target_update.step()
                updates += 1
            loss_stats = _loss_stats(terms)
        collector.update_policy_weights_()

        # --- evaluate, log, checkpoint
        row: dict[str, Any] = {}
        if frames >= next_eval or frames >= cfg.total_frames:
            last_eval = evaluate_policy(
                actor,
                env.config,
                cfg.evaluation.episodes,
                seed=cfg.evaluation.seed,
                device=device,
                backend=cfg.env.backend,
            )
            row.update({f"eval/{k}": v for k, v in last_eval.items()})
            next_eval += cfg.evaluation.interval_frames
        seconds = time.perf_counter() - start
        if row or batches % cfg.logger.log_every_batches == 0:
            row.update(
                frames=frames,
                batches=batches,
                updates=updates,
                minutes=round(seconds / 60, 3),
                frames_per_s=round((frames - first_frames) / max(seconds, 1e-9), 1),
                progress=round(progress, 4),
                **train_stats,
                **loss_stats,
            )
            log.log(row)
        bar.update(batch.numel())
        bar.set_postfix(
            eval_rate=f"{last_eval.get('exploration_rate', float('nan')):.3f}",
            train_rate=f"{train_stats.get('train/exploration_rate', float('nan')):.3f}",
        )
        if frames >= next_save:
            save()
            next_save += cfg.checkpoint.interval_frames
    bar.close()
    collector.shutdown()
    save()
    log.close()
    return last_eval


def optimise(
    terms,
    optimisers: list[torch.optim.Optimizer],
    clipped: list[list[torch.nn.Parameter]],
    max_grad_norm: float,
) -> None:
    """One optimiser step on a loss's terms: one backward of their sum (``loss_alpha``
    included when present), each group in ``clipped`` clipped to ``max_grad_norm`` (0: no
    clipping), then every optimiser's step."""
    total = terms["loss_critic"] + terms["loss_actor"]
    if "loss_alpha" in terms.keys():
        total = total + terms["loss_alpha"]
    for optimiser in optimisers:
        optimiser.zero_grad(set_to_none=True)
    total.backward()
    if max_grad_norm > 0:
        for parameters in clipped:
            torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
    for optimiser in optimisers:
        optimiser.step()


def _episode_stats(batch) -> dict[str, float]:
    """Mean end-of-episode metrics of the episodes that ended in this batch."""
    done = batch["next", "done"].squeeze(-1)
    if not bool(done.any()):
        return {}
    ended = batch["next"][done]
    returns = batch["next", "agents", "reward"].sum(-2).squeeze(-1)  # [B, T], summed over agents
    episode_return = returns.sum(-1) / batch["agents", "mask"].any(-2).sum(-1).clamp(min=1)
    return {
        "train/exploration_rate": float(ended["exploration_rate"].mean()),
        "train/collisions": float(ended["collisions"].mean()),
        "train/reward": float(episode_return.mean()),
    }


def _loss_stats(terms) -> dict[str, float]:
    stats = {}
    for key in ("loss_critic", "loss_actor", "loss_alpha", "entropy", "alpha", "q_mean"):
        if key in terms.keys():
            stats[key] = float(terms[key].detach().mean())
    if "attention_entropy" in terms.keys():  # [H]
        for h, value in enumerate(terms["attention_entropy"].detach().tolist()):
            stats[f"attention_entropy/head{h}"] = value
    if "attention_entropy_per_agent" in terms.keys():  # [H, N], NaN for slots never seen
        for h, row in enumerate(terms["attention_entropy_per_agent"].detach().tolist()):
            for i, value in enumerate(row):
                stats[f"attention_entropy/head{h}/agent{i}"] = value
    return stats


def _stop_if_diverged(terms, updates: int, save) -> None:
    for key in ("loss_critic", "loss_actor", "loss_alpha"):
        if key in terms.keys() and not torch.isfinite(terms[key]).all():
            path = save("diverged.pt")
            raise TrainingDiverged(
                f"{key} became {terms[key].item()} at update {updates}; checkpoint saved to {path}"
            )


def _wandb_run(cfg: TrainConfig, run_dir: Path):
    if cfg.logger.backend != "wandb":
        return None
    import wandb

    return wandb.init(
        project=cfg.logger.project,
        mode=cfg.logger.wandb_mode,
        dir=str(run_dir),
        config=dataclasses.asdict(cfg),
        resume="allow",
        id=run_dir.name,
    )


def to_train_config(cfg: DictConfig) -> TrainConfig:
    """The composed Hydra config as validated dataclasses (every range checked)."""
    return OmegaConf.to_object(cfg)


register_configs()


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    config = to_train_config(cfg)
    tune_malloc()
    metrics = train(config, HydraConfig.get().runtime.output_dir)
    # Hydra sweepers (e.g. Optuna) read the returned value.
    return float(metrics.get("exploration_rate", math.nan))


if __name__ == "__main__":
    main()
