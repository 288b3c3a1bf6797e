"""A test of learning, not of running: a short CI training run must beat the random policy.

The run is the default MAMECS learner on the 4-agent task, shortened (about 3 minutes on
2 cores); its greedy policy and the uniform random policy then play the same evaluation
episodes (same seeds), and the learned exploration rate must exceed random's by a margin
that chance cannot explain (four standard errors of the difference).
"""

import math

import torch

from mamecs.configs import (
    AlgorithmConfig,
    CheckpointConfig,
    CollectorConfig,
    EnvConfig,
    EvaluationConfig,
    TrainConfig,
)
from mamecs.envs import ExplorationEnv
from mamecs.envs.heuristics import RandomPolicy, run_episodes
from mamecs.train import train

EPISODES = 48
EVAL_SEED = 1_000_003


def test_short_training_beats_the_random_policy(tmp_path):
    cfg = TrainConfig(
        env=EnvConfig(preset="explore4", num_envs=12, overrides={"raster_resolution": 128}),
        collector=CollectorConfig(frames_per_batch=720),
        algorithm=AlgorithmConfig(batch_size=512, warmup_frames=7200, buffer_size=50_000),
        evaluation=EvaluationConfig(interval_frames=10**9, episodes=EPISODES, seed=EVAL_SEED),
        checkpoint=CheckpointConfig(interval_frames=10**9),
        total_frames=43_200,
        seed=0,
    )
    learned = train(cfg, tmp_path)

    env = ExplorationEnv(cfg.env.exploration_config(), num_envs=EPISODES, seed=EVAL_SEED)
    with torch.no_grad():
        rates = run_episodes(env, RandomPolicy(env, seed=0), EPISODES)["exploration_rate"].double()
    random_mean, random_std = float(rates.mean()), float(rates.std(unbiased=False))

    margin = 4 * math.sqrt((learned["exploration_rate_std"] ** 2 + random_std**2) / EPISODES)
    print(
        f"greedy learned {learned['exploration_rate']:.3f} +- {learned['exploration_rate_std']:.3f}"
        f" vs random {random_mean:.3f} +- {random_std:.3f} (margin {margin:.3f})"
    )
    assert learned["exploration_rate"] > random_mean + margin
