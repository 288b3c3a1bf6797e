"""Updates per second of MAMECSLoss with the batched attention critic and MAAC's looped one.

    python experiments/bench_train.py            # batch 1024, 4 and 16 agents
    python experiments/bench_train.py --quick    # batch 64, a few updates, for a smoke run

One update is what the trainer does per replay batch: the loss forward (critic at (o, a), the
target policy and target critic at o', the policy and the critic at o with sampled actions),
the critic's backward and Adam step, the actor's backward and Adam step, and the soft update
of the targets. Both critics have the same weights (``LoopedAttentionCritic`` loads the
batched critic's ``state_dict``) and the same observation size as the exploration env; the
batch is random, with each slot active with probability 0.75. The two variants are timed in
alternating rounds and the best round of each is kept, so that a busy machine penalises both
alike; the ratio is from this run.

Torch runs on one thread unless ``--threads`` says otherwise: on a machine shared with other
jobs, OpenMP's threads wait for each other at every op and a 2-thread run can be 10x slower
than a 1-thread one, which would measure the neighbours, not the critic.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import torch
from machine import cpu_model, version
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from mamecs.allocator import tune_malloc
from mamecs.envs import ExplorationConfig
from mamecs.losses import MAMECSLoss
from mamecs.modules import AttentionCritic, LoopedAttentionCritic, make_policy_network

N_ACTIONS = 5


def replay_batch(batch: int, n_agents: int, obs_dim: int, device: torch.device) -> TensorDict:
    """A random transition batch [B] in the exploration env's layout."""
    gen = torch.Generator().manual_seed(0)
    mask = torch.rand(batch, n_agents, generator=gen) < 0.75
    departed = mask & (torch.rand(batch, n_agents, generator=gen) < 1 / 60)
    next_mask = mask & ~departed
    now = {
        "observation": torch.randn(batch, n_agents, obs_dim, generator=gen) * mask[..., None],
        "action": torch.randint(0, N_ACTIONS, (batch, n_agents), generator=gen) * mask,
        "mask": mask,
    }
    after = {
        "observation": torch.randn(batch, n_agents, obs_dim, generator=gen) * next_mask[..., None],
        "mask": next_mask,
        "reward": torch.randn(batch, n_agents, 1, generator=gen) * mask[..., None],
        "departed": departed[..., None],
        "terminated": torch.zeros(batch, n_agents, 1, dtype=torch.bool),
    }
    td = TensorDict(
        {
            "agents": TensorDict(now, [batch, n_agents]),
            "next": TensorDict({"agents": TensorDict(after, [batch, n_agents])}, [batch]),
        },
        [batch],
    )
    return td.to(device)


class Trainer:
    """One MAMECSLoss with its optimisers and target updater, stepping a fixed batch."""

    def __init__(self, critic: torch.nn.Module, obs_dim: int, n_agents: int, device) -> None:
        torch.manual_seed(0)
        policy = make_policy_network(obs_dim, n_agents).to(device)
        self.loss = MAMECSLoss(policy, critic.to(device))
        self.updater = SoftUpdate(self.loss, tau=0.005)

        def trainable(params):
            return [p for p in params.values(True, True) if p.requires_grad]

        self.critic_opt = torch.optim.Adam(trainable(self.loss.critic_network_params), lr=1e-3)
        self.actor_opt = torch.optim.Adam(trainable(self.loss.actor_network_params), lr=1e-3)

    def update(self, batch: TensorDict) -> TensorDict:
        out = self.loss(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        out["loss_critic"].backward()
        self.critic_opt.step()
        self.actor_opt.zero_grad(set_to_none=True)
        out["loss_actor"].backward()
        self.actor_opt.step()
        self.updater.step()
        return out


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_round(trainer: Trainer, batch: TensorDict, updates: int, device) -> float:
    """Seconds per update over ``updates`` updates."""
    sync(device)
    start = time.perf_counter()
    for _ in range(updates):
        trainer.update(batch)
    sync(device)
    return (time.perf_counter() - start) / updates


def bench(n_agents: int, batch_size: int, updates: int, rounds: int, device) -> None:
    obs_dim = ExplorationConfig(n_agents_max=n_agents).observation_dim
    batched = AttentionCritic(obs_dim, N_ACTIONS, n_agents)
    looped = LoopedAttentionCritic(obs_dim, N_ACTIONS, n_agents)
    looped.load_state_dict(batched.state_dict())
    batch = replay_batch(batch_size, n_agents, obs_dim, device)
    trainers = {"batched": Trainer(batched, obs_dim, n_agents, device)}
    trainers["looped"] = Trainer(looped, obs_dim, n_agents, device)

    # Same weights, same sampled actions: the first update's losses must agree.
    first = {}
    for name, trainer in trainers.items():
        torch.manual_seed(1)
        first[name] = trainer.update(batch)
    gap = max(
        float((first["batched"][key] - first["looped"][key]).detach().abs())
        for key in ("loss_critic", "loss_actor")
    )

    best = dict.fromkeys(trainers, math.inf)
    for _ in range(rounds):
        for name, trainer in trainers.items():
            best[name] = min(best[name], timed_round(trainer, batch, updates, device))
    ratio = best["looped"] / best["batched"]
    for name in trainers:
        print(
            f"| {n_agents} | {name} | {batch_size} | {1 / best[name]:.1f} | "
            f"{1e3 * best[name]:.1f} | {ratio if name == 'batched' else 1.0:.2f} | {gap:.1e} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="batch 64, 2 rounds of 2 updates")
    parser.add_argument("--batch", type=int, default=None, help="replay batch size (1024)")
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--updates", type=int, default=None, help="updates per timed round")
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds per variant")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (1: see the module docstring)"
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    tune_malloc()  # process-wide: every contender gets it alike
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batch = args.batch or (64 if args.quick else 1024)
    updates = args.updates or (2 if args.quick else 10)
    rounds = args.rounds or (2 if args.quick else 3)
    gpu = f", GPU {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    print(
        f"machine: {cpu_model()}, {torch.get_num_threads()} torch threads, torch "
        f"{torch.__version__}, torchrl {version('torchrl')}, tensordict {version('tensordict')}, "
        f"python {platform.python_version()}; device {device}{gpu}"
    )
    print(f"\n## MAMECSLoss updates/s, best of {rounds} rounds of {updates} updates")
    print("| agents | critic | batch | updates/s | ms/update | speed-up | loss gap |")
    print("|---|---|---|---|---|---|---|")
    for n_agents in args.agents:
        bench(n_agents, batch, updates, rounds, device)


if __name__ == "__main__":
    main()
