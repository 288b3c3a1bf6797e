"""Update times of MAMECSLoss with the batched attention critic and MAAC's looped one.

    python experiments/bench_train.py            # batch 1024, 4 and 16 agents
    python experiments/bench_train.py --quick    # batch 64, a few updates, for a smoke run

One update is what the trainer does per replay batch: the loss forward (critic at (o, a), the
target policy and target critic at o', the policy and the critic at o with sampled actions),
one backward of the summed losses, both gradient norms clipped, both Adam steps, and the soft
update of the targets, with the trainer's defaults (``AlgorithmConfig``, ``CriticConfig``:
hidden 128, 4 heads, MAAC's 1/N gradient scaling and attention-logit penalty). Both critics
have the same weights (``LoopedAttentionCritic`` loads the batched critic's ``state_dict``)
and the same observation size as the exploration env; the batch is random, with each slot
active with probability 0.75. The critic's half of the update, MAAC's ``update_critic`` (the
target policy and critic at o', the critic regression, its backward, clipping and Adam step),
is timed on its own too: it is what the two critics do differently. The variants are timed in
alternating rounds of 4 updates (one collected batch's worth) and the best round of each is
kept, so that a machine whose speed drifts penalises both alike; the ratio is from this run.

Collection is timed too, as the trainer runs it: TorchRL's ``Collector`` over the default
training env (``EnvConfig``: 12 environments, the compiled step on a CPU) with the learner's
sampling actor, batches of ``CollectorConfig.frames_per_batch`` frames (one 60-step episode
of every environment), the best of ``--rounds`` batches after one untimed batch. A frame is
one environment advanced one step; agent-steps count the active slots.

``--precision`` sets the critics' arithmetic, one row set per value (default: float32 and
``auto``, the trainer's default, which is bfloat16 mixed precision on a CPU with AMX): both
critics run at the same precision in a row set, so its ratio is that of batching alone.

``--threads 1 2`` runs the whole table once per torch thread count (default: torch's own,
one per core). On a machine shared with other jobs, several threads wait for each other at
every op, so a multi-thread row partly measures the neighbours; the 1-thread row does not.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import torch
from machine import cpu_model, version
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.objectives import SoftUpdate

from mamecs.allocator import tune_malloc
from mamecs.builders import build_critic, build_learner, build_training_env
from mamecs.configs import AlgorithmConfig, CollectorConfig, CriticConfig, EnvConfig, TrainConfig
from mamecs.envs import ExplorationConfig
from mamecs.losses import MAMECSLoss
from mamecs.modules import LoopedAttentionCritic, make_policy_network
from mamecs.modules.precision import PRECISIONS, cpu_has_amx, resolve_precision
from mamecs.train import optimise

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
    """One MAMECSLoss with its optimisers and target updater, stepping a fixed batch the way
    ``mamecs.train`` does: one backward of the summed losses, both gradient norms clipped,
    both Adam steps, then the soft update of the targets."""

    def __init__(self, critic: torch.nn.Module, obs_dim: int, n_agents: int, device) -> None:
        torch.manual_seed(0)
        algorithm = AlgorithmConfig()
        policy = make_policy_network(obs_dim, n_agents).to(device)
        self.loss = MAMECSLoss(
            policy, critic.to(device), gamma=algorithm.gamma, alpha=algorithm.alpha
        )
        self.updater = SoftUpdate(self.loss, tau=algorithm.tau)
        self.max_grad_norm = algorithm.max_grad_norm

        def trainable(params):
            return [p for p in params.values(True, True) if p.requires_grad]

        self.critic_params = trainable(self.loss.critic_network_params)
        self.actor_params = trainable(self.loss.actor_network_params)
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=algorithm.lr_critic)
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=algorithm.lr_actor)

    def update(self, batch: TensorDict) -> TensorDict:
        out = self.loss(batch)
        optimise(
            out,
            [self.critic_opt, self.actor_opt],
            [self.critic_params, self.actor_params],
            self.max_grad_norm,
        )
        self.updater.step()
        return out

    def critic_update(self, batch: TensorDict) -> torch.Tensor:
        """The critic's half alone, MAAC's ``update_critic``: the target policy and critic at
        o', the critic at (o, a) with its logit penalty, backward, clipping, Adam."""
        loss, _ = self.loss.critic_loss(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic_params, self.max_grad_norm)
        self.critic_opt.step()
        return loss


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_round(update, batch: TensorDict, updates: int, device) -> float:
    """Seconds per call of ``update(batch)`` over ``updates`` calls."""
    sync(device)
    start = time.perf_counter()
    for _ in range(updates):
        update(batch)
    sync(device)
    return (time.perf_counter() - start) / updates


def bench(
    n_agents: int, batch_size: int, updates: int, rounds: int, precision: str, device
) -> None:
    obs_dim = ExplorationConfig(n_agents_max=n_agents).observation_dim
    # The trainer's critic: hidden 128, 4 heads, MAAC's 1/N gradient scaling and logit
    # penalty; both critics compute at the same precision.
    batched = build_critic(CriticConfig(precision=precision), obs_dim, N_ACTIONS, n_agents)
    looped = LoopedAttentionCritic(
        obs_dim,
        N_ACTIONS,
        n_agents,
        hidden_dim=batched.hidden_dim,
        n_heads=batched.n_heads,
        grad_scale_shared=batched.grad_scale_shared,
        attention_logit_reg=batched.attention_logit_reg,
        precision=precision,
    )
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

    kinds = {"full": "update", "critic": "critic_update"}
    best = {(name, kind): math.inf for name in trainers for kind in kinds}
    for _ in range(rounds):
        for kind, method in kinds.items():
            for name, trainer in trainers.items():
                seconds = timed_round(getattr(trainer, method), batch, updates, device)
                best[name, kind] = min(best[name, kind], seconds)
    for name in trainers:
        cells = []
        for kind in kinds:
            ratio = best["looped", kind] / best["batched", kind] if name == "batched" else 1.0
            cells += [f"{1e3 * best[name, kind]:.1f}", f"{ratio:.2f}"]
        print(
            f"| {n_agents} | {torch.get_num_threads()} | {precision} | {name} | {batch_size} | "
            f"{' | '.join(cells)} | {gap:.1e} |"
        )


def bench_collection(n_agents: int, rounds: int, device) -> None:
    """Frames/s of the trainer's collector on the default env at ``n_agents`` agents."""
    cfg = TrainConfig(env=EnvConfig(preset=f"explore{n_agents}"))
    env = build_training_env(cfg.env, seed=0, device=device)
    learner = build_learner(env, cfg.policy, cfg.critic, cfg.algorithm, device=device)
    frames_per_batch = CollectorConfig().frames_per_batch
    collector = Collector(
        env,
        learner.actor,
        frames_per_batch=frames_per_batch,
        total_frames=frames_per_batch * (rounds + 1),
        device=device,
        auto_register_policy_transforms=False,
    )
    best, agent_steps = math.inf, 0
    batches = iter(collector)
    next(batches)  # compiles the kernels, warms the allocator
    for _ in range(rounds):
        sync(device)
        start = time.perf_counter()
        batch = next(batches)
        sync(device)
        seconds = time.perf_counter() - start
        if seconds < best:
            best, agent_steps = seconds, int(batch["agents", "mask"].sum())
    collector.shutdown()
    print(
        f"| {n_agents} | {torch.get_num_threads()} | {env.num_envs} | {frames_per_batch} | "
        f"{frames_per_batch / best:,.0f} | {agent_steps / best:,.0f} | {1e3 * best:.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="batch 64, 2 rounds of 2 updates")
    parser.add_argument("--batch", type=int, default=None, help="replay batch size (1024)")
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--updates", type=int, default=None, help="updates per timed round")
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds per variant")
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=[torch.get_num_threads()],
        help="torch thread counts, one table row set each (default: one per core)",
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--precision",
        nargs="+",
        choices=PRECISIONS,
        default=["float32", "auto"],
        help="the critics' precisions, one row set each (auto: the trainer's default here)",
    )
    args = parser.parse_args()
    tune_malloc()  # process-wide: every contender gets it alike
    device = torch.device(args.device)
    precisions = dict.fromkeys(resolve_precision(p, device) for p in args.precision)
    batch = args.batch or (64 if args.quick else 1024)
    updates = args.updates or (2 if args.quick else 4)
    rounds = args.rounds or (2 if args.quick else 8)
    gpu = f", GPU {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    print(
        f"machine: {cpu_model()}, torch {torch.__version__}, torchrl {version('torchrl')}, "
        f"tensordict {version('tensordict')}, python {platform.python_version()}; "
        f"device {device}{gpu}; AMX: {cpu_has_amx()}, so the trainer's critic.precision=auto "
        f"is {resolve_precision('auto', device)}"
    )
    print(f"\n## MAMECSLoss update times, best of {rounds} rounds of {updates} updates")
    print(
        "| agents | threads | precision | critic | batch | ms/update | speed-up | "
        "ms/critic update | speed-up | loss gap |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n_agents in args.agents:
            for precision in precisions:
                bench(n_agents, batch, updates, rounds, precision, device)
    print(f"\n## Collection (the trainer's Collector), best of {rounds} batches")
    print("| agents | threads | num_envs | frames/batch | frames/s | agent-steps/s | ms/batch |")
    print("|---|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n_agents in args.agents:
            bench_collection(n_agents, rounds, device)


if __name__ == "__main__":
    main()
