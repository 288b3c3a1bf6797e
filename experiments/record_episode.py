"""Records one episode of the exploration task as an animation, one frame per step.

    python experiments/record_episode.py                                  # explore16, random
    python experiments/record_episode.py --preset explore4 --policy frontier --seed 3
    python experiments/record_episode.py --output experiments/results/ep.gif --fps 8 --size 384
    python experiments/record_episode.py --checkpoint runs/DATE/TIME/checkpoints/last.pt

The episode runs on a single-environment ``ExplorationEnv`` from reset to ``max_steps`` (60),
so the animation has ``max_steps + 1`` frames: the reset frame and one after every step.
With ``--checkpoint`` the trained policy acts greedily, on the task it was trained on
(``--preset`` and ``--policy`` are then ignored); the checkpoint is loaded with
``weights_only=True``. GIF is written by imageio's pillow plugin; MP4 needs the
``imageio-ffmpeg`` package.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.heuristics import FrontierPolicy, RandomPolicy
from mamecs.envs.rendering import render_state

PRESETS = {"explore4": ExplorationConfig.explore4, "explore16": ExplorationConfig.explore16}
POLICIES = ("random", "frontier")
DEFAULT_OUTPUT = Path(__file__).resolve().parent / "results" / "episode.gif"


def make_policy(env: ExplorationEnv, name: str, seed: int):
    """A scripted policy of ``mamecs.envs.heuristics``; the episode depends on ``seed`` only."""
    if name == "random":
        return RandomPolicy(env, seed=seed)
    return FrontierPolicy(env)


def run_episode(
    preset: str = "explore16",
    policy: str = "random",
    seed: int = 0,
    size: int = 512,
    checkpoint: Path | None = None,
) -> list[np.ndarray]:
    """Every frame of one episode: the reset frame, then one after each step."""
    if checkpoint is not None:
        from mamecs.builders import learner_from_checkpoint

        learner, config = learner_from_checkpoint(checkpoint)
        env = ExplorationEnv(config, num_envs=1, seed=seed)
        act = learner.actor
    else:
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
        env = ExplorationEnv(PRESETS[preset](), num_envs=1, seed=seed)
        act = make_policy(env, policy, seed)
    td = env.reset()
    frames = [render_state(env, 0, size)]
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(env.config.max_steps):
            td = env.step(act(td)).get("next")
            frames.append(render_state(env, 0, size))
            if bool(td.get("done").any()):
                break
    return frames


def write_animation(frames: Sequence[np.ndarray], output: Path, fps: float) -> None:
    """Writes ``frames`` to ``output`` (.gif with pillow, .mp4 with imageio-ffmpeg)."""
    import imageio.v2 as imageio_v2
    import imageio.v3 as iio

    suffix = output.suffix.lower()
    if suffix == ".gif":
        # Pillow takes the frame duration in milliseconds; loop=0 repeats forever.
        iio.imwrite(output, np.stack(frames), plugin="pillow", duration=1000.0 / fps, loop=0)
    elif suffix == ".mp4":
        _require_ffmpeg(output)
        # macro_block_size=1: the frame side (--size) need not be a multiple of 16.
        with imageio_v2.get_writer(output, fps=fps, macro_block_size=1) as writer:
            for frame in frames:
                writer.append_data(frame)
    else:
        raise ValueError(f"--output must end in .gif or .mp4, got {output}")


def _require_ffmpeg(output: Path) -> None:
    """Raises a clear error when MP4 cannot be written (imageio needs imageio-ffmpeg)."""
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        raise RuntimeError(
            f"writing {output} needs the imageio-ffmpeg package, which is not installed; "
            "write a .gif instead (--output episode.gif)"
        )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="explore16")
    parser.add_argument("--policy", choices=POLICIES, default="random")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="a .gif or .mp4 path")
    parser.add_argument("--fps", type=float, default=6.0)
    parser.add_argument("--size", type=int, default=512, help="frame side in pixels")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="a training checkpoint: its greedy policy"
    )
    args = parser.parse_args(argv)
    if args.checkpoint is not None and not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint} is not a file")
    if args.output.suffix.lower() not in (".gif", ".mp4"):
        parser.error(f"--output must end in .gif or .mp4, got {args.output}")
    if args.fps <= 0:
        parser.error(f"--fps must be > 0, got {args.fps}")
    if args.size < 16:
        parser.error(f"--size must be >= 16, got {args.size}")
    return args


def main(argv: Sequence[str] | None = None) -> Path:
    """Records the episode the command line asks for; returns the path written."""
    args = parse_args(argv)
    if args.output.suffix.lower() == ".mp4":
        _require_ffmpeg(args.output)  # before the episode, not after a minute of rendering
    start = time.perf_counter()
    frames = run_episode(args.preset, args.policy, args.seed, args.size, args.checkpoint)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    write_animation(frames, args.output, args.fps)
    elapsed = time.perf_counter() - start
    print(f"wrote {len(frames)} frames to {args.output} in {elapsed:.1f} s", file=sys.stderr)
    return args.output


if __name__ == "__main__":
    main()
