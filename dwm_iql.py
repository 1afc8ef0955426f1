"""DWM-IQL: implicit Q-learning (IQL) on targets from the futures of a Diffusion World Model (DWM).

Q regresses to the lambda-return of Diffusion-MVE (model-based value expansion, MVE, over DWM
futures) through V at the imagined states (paper Alg. 2, Alg. C.2, App. E); `--world-model none`
trains plain IQL on the dataset's transitions.

    python train_dwm.py --env hopper-medium-v2          # once: the DWM checkpoint
    python dwm_iql.py --env hopper-medium-v2 --horizon 5

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; DWM-IQL's networks, `lambda_return` and
`expectile_loss` (`# ALGO LOGIC`); `main`, whose loop quotes each line of Alg. C.2; then the copied
blocks, the same in every script: data, the DWM's network and sampler, utilities, the target watch
(a bound on each temporal-difference (TD) target, an alarm), rollout cache, evaluation, resume."""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib.util
import io
import itertools
import json
import math
import os
import random
import sys
import tempfile
import time
import urllib.request
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn.functional as F
import tyro
from torch import nn
from torch.distributions import TanhTransform, TransformedDistribution
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    # --- experiment ---
    exp_name: str = "dwm_iql"
    """name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where to train: `auto` takes CUDA when it is available"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "dwm"
    """the wandb project name"""
    output_dir: str = "runs"
    """root folder of run directories; DWM checkpoints are looked up in {output-dir}/dwm"""
    resume: bool = False
    """continue the newest run of this command in --output-dir from its last evaluation"""
    # --- data ---
    env: str | None = None
    """D4RL name, Minari id (mujoco/hopper/medium-v0); None: the file's task or hopper-medium-v2"""
    dataset_path: str | None = None
    """a D4RL-format HDF5 file, not the download; its name (maze2d-umaze-local) gives its task"""
    data_dir: str = "~/.d4rl/datasets"
    """where D4RL files are found or downloaded to (D4RL's own cache)"""
    eval_env: str | None = None
    """gymnasium env of the data (None: from --env, e.g. Hopper-v4)"""
    # --- world model and Diffusion-MVE (paper Alg. 2, App. D.3) ---
    world_model: Literal["dwm", "none"] = "dwm"
    """`dwm`: Diffusion-MVE targets from the DWM; `none`: IQL on the dataset's transitions"""
    checkpoint: str | None = None
    """DWM checkpoint written by train_dwm.py (None: {output-dir}/dwm/{dataset}.pt)"""
    horizon: int = 5
    """H, imagined steps in the target, 1 <= H < T (the paper searches 1, 3, 5, 7)"""
    rtg: float | None = None
    """g_eval, the return-to-go (RTG) the DWM is conditioned on (None: DEFAULT_RTG's, per task)"""
    guidance: float = 1.2
    """classifier-free guidance weight omega (Decision Diffuser's 1.2; the paper gives none)"""
    sampling_steps: int = 3
    """N, stride-sampling steps (the paper's value)"""
    temperature: float = 0.5
    """noise temperature alpha of sampling (the paper's value)"""
    futures_per_pair: int = 0
    """M > 0: M futures per pair, sampled once into {output-dir}/rollout_cache; 0: each iteration"""
    cache_batch_size: int = 4096
    """futures per DWM call while the cache is built (on a GPU: as many as its memory holds)"""
    lam: float = 0.95
    """lambda of the lambda-return (paper App. E); 1: the plain H-step Diffusion-MVE target"""
    # --- IQL (paper App. D, Table D.1) ---
    num_iterations: int = 500_000
    """reinforcement learning (RL) iterations (paper: 5e5 with a world model, 1e6 without)"""
    batch_size: int = 128
    """dataset pairs per iteration (the paper's value)"""
    gamma: float = 0.99
    """discount (the paper's value)"""
    learning_rate: float = 3e-4
    """Adam learning rate of the actor, the critics and the value network (the paper's value)"""
    tau: float = 0.005
    """target network's exponential moving average (EMA) rate (the paper's w)"""
    expectile: float = 0.7
    """expectile of the value loss (the paper's tau)"""
    beta: float = 3.0
    """inverse temperature of the advantage weights (the paper's value)"""
    max_weight: float = 100.0
    """clip of the advantage weights (the paper's value)"""
    target_bound: Literal["data", "none"] = "data"
    """`data`: bound TD targets by the data's returns (docs/decisions.md, "Bounded TD targets")"""
    # --- evaluation and logging ---
    eval_every: int = 5_000
    """evaluate the policy every this many iterations"""
    eval_episodes: int = 10
    """episodes per evaluation (the paper's value)"""
    log_every: int = 1_000
    """print progress and log scalars every this many iterations"""


# The range of every numeric flag, checked before any work (`check_args`).
ARG_INTERVALS = {
    "horizon": "[1, inf)", "rtg": "(-inf, inf)", "guidance": "[0, inf)", "temperature": "[0, inf)",
    "sampling_steps": "[1, inf)", "futures_per_pair": "[0, inf)", "cache_batch_size": "[1, inf)",
    "lam": "[0, 1]", "num_iterations": "[1, inf)", "batch_size": "[1, inf)", "gamma": "[0, 1)",
    "learning_rate": "(0, inf)", "tau": "(0, 1]", "expectile": "(0, 1)", "beta": "[0, inf)",
    "max_weight": "(0, inf)", "eval_every": "[1, inf)", "eval_episodes": "[1, inf)",
    "log_every": "[1, inf)"}  # fmt: skip


# ALGO LOGIC: DWM-IQL (paper App. C.2); the copied blocks after `main` are the infrastructure.

# g_eval by default, per task (most files, medium-expert files): the middle of the paper's range
# (App. D, Table D.2); for the mazes, where it gives none, 0.3, about the 99th percentile of the
# RTGs of maze2d-umaze-local's windows (docs/decisions.md, "The mazes").
DEFAULT_RTG = {"hopper": (0.7, 0.8), "walker2d": (0.7, 0.9), "halfcheetah": (0.5, 0.7)}


class Transitions(NamedTuple):  # the dataset's transitions, on the device
    observations: torch.Tensor  # (N, obs_dim), dataset units (the DWM's input)
    actions: torch.Tensor  # (N, act_dim)
    rewards: torch.Tensor  # (N,)
    next_observations: torch.Tensor  # (N, obs_dim)
    continues: torch.Tensor  # (N,) 0 where the transition ends in a true terminal, else 1


def mlp(in_dim: int, out_dim: int, hidden: int = 256) -> nn.Sequential:
    """A multilayer perceptron (MLP), two hidden layers of 256 ReLU units (IQL's, paper App. D)."""
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class Actor(nn.Module):
    """Tanh-Normal policy a = tanh(u), u ~ N(mu(s), exp(log_std)^2), a state-free std as in IQL."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.net = mlp(obs_dim, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) of dataset actions, with the tanh change of variables. Actions are first
        pulled inside |a| <= 0.999: soft actor-critic policies' data lies on the bound (atanh is
        infinite), and at 1 - 1e-6 (atanh 7.25) a few actions would dominate the actor's loss."""
        std = self.log_std.clamp(-5, 2).exp()  # unvalidated: a check is a GPU sync per call
        normal = torch.distributions.Normal(self.net(obs), std, validate_args=False)
        pi = TransformedDistribution(normal, TanhTransform(cache_size=1), validate_args=False)
        return pi.log_prob(action.clamp(-0.999, 0.999)).sum(-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action of evaluation: tanh of the mean."""
        return torch.tanh(self.net(obs))


class Critic(nn.Module):  # twin Q networks
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def lambda_return(rewards, continues, values, gamma: float, lam: float) -> torch.Tensor:
    """Diffusion-MVE's lambda-return (paper App. E, Eq. E.2, as docs/decisions.md reads it).
    rewards, continues: (batch, H), continues[:, h] = 0 when step t+h ends the episode in a true
    terminal; values: (batch, H), values[:, h] = V(s_hat_{t+h+1}). From Q_{t+H} = V(s_hat_{t+H})
    back to h = 0: Q_{t+h} = r_{t+h} + gamma c_{t+h} ((1 - lam) V(s_hat_{t+h+1}) + lam Q_{t+h+1}).
    Past a terminal nothing more is added, neither reward nor value."""
    target = values[:, -1]
    for h in reversed(range(rewards.shape[1])):
        target = rewards[:, h] + gamma * continues[:, h] * ((1 - lam) * values[:, h] + lam * target)
    return target


def expectile_loss(difference: torch.Tensor, expectile: float) -> torch.Tensor:
    """L(u) = |expectile - 1(u < 0)| u^2, the paper's L^tau (Eq. C.4)."""
    return (torch.abs(expectile - (difference < 0).float()) * difference.pow(2)).mean()


def iql_reward_scale(dataset: Dataset) -> float:
    """IQL's reward scale, 1000 / (max - min episode return) (Kostrikov et al.'s for locomotion),
    applied here to every task, the mazes too (docs/decisions.md, "The mazes")."""
    returns = [segment.sum() for segment in np.split(dataset.rewards, dataset.episode_ends[:-1])]
    return 1000.0 / max(max(returns) - min(returns), 1e-6)


def target_steps(futures: Futures, horizon: int, reward_scale: float):
    """r_t..r_{t+H-1} (scaled), continues, s_hat_{t+1..t+H} of DWM futures, sampled now or cached;
    once a future's terminal flag d is set its continues are 0: no bootstrap through a terminal."""
    rewards = futures.rewards[:, :horizon] * reward_scale
    return rewards, 1.0 - futures.terminals[:, :horizon].float(), futures.states[:, 1 : horizon + 1]


def main(args: Args) -> None:
    """DWM-IQL (or IQL with --world-model none): the data, the networks, the loop."""
    check_args(args, ARG_INTERVALS)
    device = resolve_device(args.device)
    for seed_rng in (random.seed, np.random.seed, torch.manual_seed):
        seed_rng(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    require(dataset.eval_env != "", NO_ANTMAZE_ENV)  # before training: the runs evaluate
    obs_dim, act_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    default_rtg = DEFAULT_RTG.get(dataset.task, (0.3, 0.3))[int("medium-expert" in dataset.name)]
    rtg = args.rtg if args.rtg is not None else default_rtg
    checkpoint_path, world_model, setting = None, None, "dataset transitions"
    if args.world_model == "dwm":
        default_path = default_checkpoint_path(args.output_dir, dataset.name)
        checkpoint_path = Path(args.checkpoint) if args.checkpoint else default_path
        world_model = load_dwm_checkpoint(checkpoint_path, dataset, device)
        T, K = world_model.horizon, len(world_model.alpha_bar) - 1
        require(args.horizon < T, f"--horizon {args.horizon} must be in [1, T) with T = {T}")
        k_ok = args.sampling_steps <= K
        require(k_ok, f"--sampling-steps must be at most the checkpoint's K = {K}")
        setting = f"DWM {checkpoint_path}, H = {args.horizon}, g_eval = {rtg}, lambda = {args.lam}"

    columns = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations)
    continues = 1.0 - torch.as_tensor(dataset.terminals, device=device).float()
    data = Transitions(*(torch.as_tensor(column, device=device) for column in columns), continues)
    obs_mean, obs_std = data.observations.mean(0), data.observations.std(0) + 1e-3

    def normalize(obs: torch.Tensor) -> torch.Tensor:
        return (obs - obs_mean) / obs_std

    def rollout(batch: Transitions) -> Futures:  # all T steps, whatever H: one cache for every H
        return sample_futures(world_model, *batch[:2], torch.full_like(batch.rewards, rtg),
                              args.guidance, args.sampling_steps, args.temperature)  # fmt: skip

    def update(optimizer: torch.optim.Adam, loss: torch.Tensor) -> torch.Tensor:  # one Adam step
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss  # for the log

    reward_scale = iql_reward_scale(dataset)  # applied to dataset and imagined rewards alike
    bound = args.target_bound == "data"
    watch = TargetWatch(data.rewards * reward_scale, dataset.episode_ends, args.gamma, bound)
    actor, critic = Actor(obs_dim, act_dim).to(device), Critic(obs_dim, act_dim).to(device)
    value, critic_target = mlp(obs_dim, 1).to(device), copy.deepcopy(critic)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate)
    value_optimizer = torch.optim.Adam(value.parameters(), lr=args.learning_rate)

    algorithm, size = ("DWM-IQL" if world_model else "IQL"), len(data.rewards)
    print(f"{algorithm} on {dataset.name} ({size} transitions), {setting}, device {device}")
    exp_name = args.exp_name if world_model else args.exp_name.removeprefix("dwm_")  # no DWM: iql
    parts = {"actor": actor, "critic": critic, "value": value, "critic_target": critic_target,
             "actor_optimizer": actor_optimizer, "critic_optimizer": critic_optimizer,
             "value_optimizer": value_optimizer, "watch": watch}  # fmt: skip
    run_dir, state = start_run(args, f"{dataset.name}__{exp_name}__{args.seed}", parts, device)
    start_time, cache, cache_report = time.time() - state["wall_time_s"], None, None
    if world_model and args.futures_per_pair > 0:  # no learner in the key: any run may share it
        key = {"rtg": rtg, "guidance": args.guidance, "sampling_steps": args.sampling_steps,
               "temperature": args.temperature}  # fmt: skip
        cache, cache_report = rollout_cache(rollout, data, checkpoint_path, key, args)
    if args.track:  # wandb mirrors the tensorboard scalars (CleanRL)
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=state["iterations_done"] + 1)  # no step twice
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    evaluations, train_time, tick = state["evaluations"], state["train_time"], time.time()
    # One iteration: a batch of dataset pairs (s_t, a_t); a DWM future of each, sampled given g_eval
    # (a return-to-go, gamma 0.99, divided by the task's RTG scale: hopper's 0.7 is 280 in reward
    # units) or cached; the target y, the lambda-return of its (IQL-scaled) rewards and V at its
    # states, clipped to the returns the data allows (the bound, not in the paper: decisions.md,
    # "Bounded TD targets"); then V, the critic towards y, and the actor (advantage-weighted).
    for iteration in range(state["iterations_done"] + 1, args.num_iterations + 1):
        # ALGO LOGIC (paper Alg. C.2): "Sample state-action pair (s_t, a_t) from D_offline"
        index = torch.randint(len(data.rewards), (args.batch_size,), device=device)
        batch = Transitions(*(column[index] for column in data))
        obs = normalize(batch.observations)

        with torch.no_grad():
            # "Sample r_t, s_{t+1}, ..., s_{t+T-1}, r_{t+T-1} ~ p_theta(. | s_t, a_t, g_eval)"
            if cache:  # one of the M cached futures of each pair
                choice = torch.randint(args.futures_per_pair, (args.batch_size,), device=device)
            if world_model:  # a cached future and a fresh one go to the target alike
                futures = Futures(*(x[index, choice] for x in cache)) if cache else rollout(batch)
                rewards, continues, future_obs = target_steps(futures, args.horizon, reward_scale)
            else:  # model-free IQL: the dataset's own next state
                rewards, continues = batch.rewards[:, None] * reward_scale, batch.continues[:, None]
                future_obs = batch.next_observations[:, None]
            # "y = sum_h gamma^h r_{t+h} + gamma^H V(s_hat_{t+H})", as its lambda-return (App. E)
            future_values = value(normalize(future_obs)).squeeze(-1)  # (batch, H)
            target = watch(lambda_return(rewards, continues, future_values, args.gamma, args.lam))
            target_q = torch.min(*critic_target(obs, batch.actions))

        # "update the V-value network": expectile regression on min_i Q_bar_i(s, a) (Eq. C.4)
        v = value(obs).squeeze(-1)
        value_loss = update(value_optimizer, expectile_loss(target_q - v, args.expectile))

        # "update the critic": both Q_phi_i regress to y
        q1, q2 = critic(obs, batch.actions)
        critic_loss = update(critic_optimizer, F.mse_loss(q1, target) + F.mse_loss(q2, target))

        # "update the actor": advantage-weighted regression, exp(beta (min_i Q_i - V)) clipped
        # (C.5), Q the online critics as Alg. C.2 has it (CORL's IQL: the target ones; decisions.md)
        weights = torch.exp(args.beta * (torch.min(q1, q2) - v).detach()).clamp(max=args.max_weight)
        actor_loss = update(actor_optimizer, -(weights * actor.log_prob(obs, batch.actions)).mean())

        with torch.no_grad():  # "update the target networks", every iteration (Table D.1), fused
            torch._foreach_lerp_([*critic_target.parameters()], [*critic.parameters()], args.tau)

        if iteration % args.log_every == 0:
            speed = iteration / (train_time + time.time() - tick)
            mean_target, outside = watch.check(iteration)  # the raw targets since the last check
            scalars = {
                "losses/critic": critic_loss.item(), "losses/value": value_loss.item(),
                "losses/actor": actor_loss.item(),
                "values/bootstrap": future_values[:, -1].mean().item(),  # V at s_hat_{t+H}, against
                "values/v_data": v.mean().item(),  # ... V at the dataset's s_t
                "values/mean_raw_target": mean_target, "values/target_outside_fraction": outside,
                "charts/alarm": watch.level(), "charts/iterations_per_second": speed}  # fmt: skip
            for name, number in scalars.items():
                ok = math.isfinite(number) or not name.startswith("losses/")
                require(ok, f"{name} is {number} at iteration {iteration}; lower --learning-rate")
                writer.add_scalar(name, number, iteration)
            score = f" | last score {evaluations[-1]['normalized_mean']:.1f}" if evaluations else ""
            eta = (args.num_iterations - iteration) / speed / 60
            print(f"iteration {iteration}/{args.num_iterations} | {speed:.1f} it/s | critic "
                  f"{critic_loss.item():.3f} | actor {actor_loss.item():.3f} | mean raw target "
                  f"{mean_target:.1f}{score} | eta {eta:.0f} min{watch.alarm()}")  # fmt: skip

        if iteration % args.eval_every == 0 or iteration == args.num_iterations:
            train_time += time.time() - tick
            returns = evaluate(actor, dataset.evaluation, args.eval_episodes, args.seed, obs_mean,
                               obs_std)  # fmt: skip
            scores = np.array([normalized_score(dataset.evaluation, r) for r in returns])
            mean_target, outside = watch.check(iteration)
            evaluations.append({
                "iteration": iteration, "return_mean": float(returns.mean()),
                "return_std": float(returns.std()), "normalized_mean": float(scores.mean()),
                "normalized_std": float(scores.std()),
                "mean_raw_target": mean_target, "target_outside_fraction": outside})  # fmt: skip
            writer.add_scalar("charts/return", returns.mean(), iteration)
            writer.add_scalar("charts/normalized_score", scores.mean(), iteration)
            print(f"evaluation at {iteration}: return {returns.mean():.1f} +- {returns.std():.1f}, "
                  f"normalized score {scores.mean():.1f} (D4RL 0-100)")  # fmt: skip
            # The policy and results.json after every evaluation: an interrupted run keeps them.
            policy = {"actor": actor.state_dict(), "act_dim": act_dim, "obs_mean": obs_mean,
                      "obs_std": obs_std, "evaluation": dataset.evaluation}  # fmt: skip
            save_atomically(policy, run_dir / "policy.pt")
            results = {
                "algorithm": algorithm, "dataset": dataset.name, "evaluation": dataset.evaluation,
                "config": vars(args) | {"rtg": rtg}, "iterations_done": iteration,
                "dwm_checkpoint": str(checkpoint_path) if checkpoint_path else None,
                "evaluations": evaluations, "cpu_time_s": state["cpu_time_s"] + time.process_time(),
                "iterations_per_second": iteration / train_time, "rollout_cache": cache_report,
                "wall_time_s": time.time() - start_time, **watch.report()}  # fmt: skip
            save_atomically(results, run_dir / "results.json")
            save_training_state(run_dir, args, parts, results | {"train_time": train_time})
            tick = time.time()

    writer.close()
    print(f"final normalized score {scores.mean():.1f}; wrote {run_dir / 'results.json'}")


# --- copied block: d4rl-data (keep identical in every script) ---
# D4RL's server, or a mirror: D4RL_URL=https://host/d4rl/{file}, {file} as in D4RL_FILES below
D4RL_URL = os.environ.get("D4RL_URL", "http://rail.eecs.berkeley.edu/datasets/offline_rl/{file}")
D4RL_SPLITS = ("random", "medium", "medium-replay", "medium-expert", "expert")
D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
# Per task: the gymnasium env of the data and its (obs, act) sizes, the reference returns of the
# normalized score, the return-to-go (RTG) scale (paper App. A). Locomotion: D4RL's v2 data, v4
# envs (the MuJoCo model of D4RL's gym v3), D4RL's references. maze2d: D4RL's sparse-reward mazes in
# gymnasium-robotics' point mazes (the same layouts), evaluated as D4RL does (the goal fixed at the
# cell marked G in D4RL's maze, (row, column) here; 300, 600, 800 steps); the references: the random
# policy and D4RL's waypoint controller measured on these envs by tools/build_dataset.py (D4RL's
# own, for its env: 23.85 / 161.86, 13.13 / 277.39, 6.7 / 273.99); RTG scale 100 = 1 / (1 - gamma),
# a reward at every step (docs/decisions.md, "RTG"). antmaze: the ant's qpos, qvel (D4RL's 29), run
# as D4RL does, from the reset cell until the goal ends it: the score is the success rate (0 / 1).
TASKS = {
    "hopper": {"eval_env": "Hopper-v4", "dims": (11, 3), "random": -20.272305, "expert": 3234.3,
               "rtg_scale": 400.0},
    "walker2d": {"eval_env": "Walker2d-v4", "dims": (17, 6), "random": 1.629008, "expert": 4592.3,
                 "rtg_scale": 550.0},
    "halfcheetah": {"eval_env": "HalfCheetah-v4", "dims": (17, 6), "random": -280.178953,
                    "expert": 12135.0, "rtg_scale": 1200.0},
    "maze2d-umaze": {"eval_env": "PointMaze_UMaze-v3", "dims": (4, 2), "random": 17.2,
                     "expert": 218.94, "rtg_scale": 100.0, "goal_cell": (1, 1), "cells": (5, 5)},
    "maze2d-medium": {"eval_env": "PointMaze_Medium-v3", "dims": (4, 2), "random": 12.78,
                      "expert": 415.94, "rtg_scale": 100.0, "goal_cell": (6, 6), "cells": (8, 8)},
    "maze2d-large": {"eval_env": "PointMaze_Large-v3", "dims": (4, 2), "random": 5.71,
                     "expert": 559.39, "rtg_scale": 100.0, "goal_cell": (7, 9), "cells": (9, 12)},
} | {f"antmaze-{env.lower()}": {"eval_env": f"AntMaze_{env}-v5", "dims": (29, 8),
     "random": 0.0, "expert": 1.0, "rtg_scale": 100.0, "goal_cell": goal, "reset_cell": reset}
     for env, goal, reset in (("UMaze", (1, 1), (3, 1)), ("Medium", (6, 6), (1, 1)),
                              ("Large", (7, 9), (1, 1)))}  # fmt: skip
# D4RL's files: gym_mujoco_v2/hopper_medium-v2.hdf5 for hopper-medium-v2, ...; maze2d/
# maze2d-umaze-sparse-v1.hdf5 for maze2d-umaze-v1, ...; antmaze-umaze-v2's own name
D4RL_FILES = {f"{t}-{split}-v2": f"gym_mujoco_v2/{t}_{split.replace('-', '_')}-v2.hdf5"
              for t in ("hopper", "walker2d", "halfcheetah") for split in D4RL_SPLITS}  # fmt: skip
D4RL_FILES |= {f"{t}-v1": f"maze2d/{t}-sparse-v1.hdf5" for t in TASKS if "cells" in TASKS[t]}
D4RL_FILES["antmaze-umaze-v2"] = "ant_maze_v2/Ant_maze_u-maze_noisy_multistart_False_multigoal_" \
    "False_sparse_fixed.hdf5"  # fmt: skip
D4RL_NAMES = {Path(file).name: name for name, file in D4RL_FILES.items()}  # D4RL's file: its name


def task_of(env: str, eval_env: str | None) -> str:
    """The TASKS key of a dataset name (its prefix) or of an eval env (its id up to the version)."""
    if eval_env is None:
        return next((task for task in TASKS if env == task or env.startswith(f"{task}-")), "")
    base = eval_env.split("-v")[0].lower().removesuffix("_diverse_gr")  # Minari's diverse ant mazes
    return next((t for t, s in TASKS.items() if s["eval_env"].split("-v")[0].lower() == base), "")


class Dataset(NamedTuple):
    name: str  # D4RL's name (of its file too), another file's stem, the Minari id with - for /
    task: str  # a key of TASKS
    eval_env: str
    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32
    next_observations: np.ndarray  # (N, obs_dim) float32
    terminals: np.ndarray  # (N,) bool: the transition ends the episode in a true terminal state
    episode_ends: np.ndarray  # (episodes,) one past each episode's last transition
    flags: str  # the command-line flags that load this data again (for the hints of errors)
    evaluation: dict  # its task's TASKS entry as this data has it: eval env, references, goal


def download_d4rl(name: str, path: Path) -> None:
    """Download a D4RL file with progress to a temporary file, renamed into place when complete."""
    url, part = D4RL_URL.format(file=D4RL_FILES[name]), path.with_suffix(".part")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        urllib.request.urlretrieve(url, part, lambda blocks, size, total: print(
            f"\r{url}: {blocks * size / 2**20:.0f} / {total / 2**20:.0f} MiB", end=""))  # fmt: skip
        os.replace(part, path)
    except OSError as error:  # urllib's URLError is an OSError
        part.unlink(missing_ok=True)
        sys.exit(f"error: cannot download {url} ({error}); put the file at {path} or set D4RL_URL")
    print()


def load_minari(dataset_id: str, eval_env: str | None) -> Dataset:
    """A Minari dataset (downloaded when missing, with Minari's progress) as D4RL's transitions,
    evaluated on the env it recovers, a maze's as make_eval_envs makes it (Minari's umaze map is
    mirrored, Minari issue #304), scored by its metadata's ref_min_score, ref_max_score (or nan)."""
    found = importlib.util.find_spec("minari") is not None
    require(found, f"{dataset_id} is a Minari id; it needs minari: pip install 'minari[hdf5,hf]'")
    import minari  # only here: a D4RL run does not need it

    try:
        data = minari.load_dataset(dataset_id, download=True)
        with data.recover_environment(eval_env=True) as recovered:
            spec, registered = recovered.spec, gym.spec(recovered.spec.id)
    except Exception as error:  # noqa: BLE001 - a set that is not here fails in its download's ways
        reason = next(iter(str(error).splitlines()), type(error).__name__)
        sys.exit(f"error: cannot load Minari {dataset_id!r} ({reason}); check the id, the network")
    task = task_of("", eval_env or spec.id)
    require(task, f"{dataset_id} is data of {eval_env or spec.id}: none of the tasks here (TASKS)")
    maze = "goal_cell" in TASKS[task]  # made with its own map and goal settings, always
    settings = spec.kwargs, spec.max_episode_steps  # make_eval_envs makes the registered env
    own = settings != (registered.kwargs, registered.max_episode_steps) and not maze
    require(not own, f"{dataset_id} was made on {spec.id} with settings of its own {settings}")
    eval_env = eval_env or (TASKS[task]["eval_env"] if maze else spec.id)
    episodes = list(data.iterate_episodes())  # each: T + 1 observations; T actions, rewards, flags
    observations = [episode.observations for episode in episodes]
    if isinstance(data.observation_space, gym.spaces.Dict):  # a maze's, laid out as D4RL's: the
        # point's observation is [x, y, vx, vy]; the ant's 27 numbers follow its x, y (D4RL's 29)
        parts = ["achieved_goal"] * ("reset_cell" in TASKS[task]) + ["observation"]
        observations = [np.concatenate([obs[part] for part in parts], 1) for obs in observations]
    steps = [(o[:-1], e.actions, e.rewards, o[1:]) for o, e in zip(observations, episodes)]
    columns = [np.concatenate(column).astype(np.float32) for column in zip(*steps)]
    dims, env_dims = (columns[0].shape[1], columns[1].shape[1]), TASKS[task]["dims"]
    require(dims == env_dims, f"{eval_env} has (obs, act) sizes {env_dims} but {dataset_id} {dims}")
    references = [data.storage.metadata.get(f"ref_{end}_score") for end in ("min", "max")]
    # antmaze's score is D4RL's success rate; Minari's references are returns of episodes that go on
    low, high = (0.0, 1.0) if "reset_cell" in TASKS[task] else references
    if low is None or high is None:
        low = high = math.nan
        print(f"note: {dataset_id} has no ref_min_score, ref_max_score in its metadata: its "
              "normalized scores are nan; read its returns")  # fmt: skip
    evaluation = TASKS[task] | {"eval_env": eval_env, "random": float(low), "expert": float(high)}
    terminals = np.concatenate([e.terminations for e in episodes]).astype(bool)
    ends = np.cumsum([len(e) for e in episodes])
    name, flags = dataset_id.replace("/", "-"), f"--env {dataset_id}"  # name: a file's, a folder's
    return Dataset(name, task, eval_env, *columns, terminals, ends, flags, evaluation)


def load_dataset(env: str | None, dataset_path: str | None, data_dir: str, eval_env: str | None):
    """Read a D4RL-format HDF5 file (downloaded when missing) or a Minari dataset (an id with a `/`,
    load_minari); every problem is a one-line error. Without --env, a file named after its task
    (maze2d-umaze-local.hdf5, D4RL's walker2d_medium-v2.hdf5) is its task's, others hopper's."""
    stem = D4RL_NAMES.get(Path(dataset_path).name, Path(dataset_path).stem) if dataset_path else ""
    env = env or (stem if task_of(stem, None) else "hopper-medium-v2")
    if dataset_path is None and "/" in env:  # mujoco/hopper/medium-v0, ...
        return load_minari(env, eval_env)
    if dataset_path is None:
        names = ", ".join(D4RL_FILES)
        require(env in D4RL_FILES, f"unknown dataset {env!r}; choose one of {names} or a Minari id")
    path = Path(dataset_path or Path(data_dir).expanduser() / Path(D4RL_FILES.get(env, "-")).name)
    if dataset_path is None and not path.exists():
        download_d4rl(env, path)
    require(path.exists(), f"no dataset file at {path}; check --dataset-path")
    name, task = (env if dataset_path is None else stem), task_of(env, eval_env)
    known = ", ".join(spec["eval_env"] for spec in TASKS.values() if spec["eval_env"])
    require(task or eval_env is None, f"--eval-env {eval_env} is not one of {known}")
    require(task, f"cannot tell the task of {env!r}; name it by --eval-env, e.g. Hopper-v4")
    try:
        with h5py.File(path, "r") as file:
            keys = [key for key in D4RL_KEYS if isinstance(file.get(key), h5py.Dataset)]
            arrays = {key: file[key][()] for key in keys}
    except OSError as error:
        sys.exit(f"error: cannot read {path} as HDF5 ({error}); re-download it or fix the path")
    # maze2d and antmaze files hold no next_observations (D4RL's qlearning_dataset makes them)
    derive_next = "next_observations" not in arrays
    for key in (key for key in D4RL_KEYS if key != "next_observations" or not derive_next):
        require(key in arrays, f"{path} is not a D4RL dataset: it has no array {key!r}")
        array, rank = arrays[key], 1 if key in ("rewards", "terminals", "timeouts") else 2
        require(array.dtype.kind in "biuf", f"{path}: {key} holds {array.dtype} data, not numbers")
        shaped = array.ndim > 0 and (array.ndim == rank or array.shape[1:] == (1,))
        shape = "(transitions, size)" if rank == 2 else "(transitions,)"
        require(shaped, f"{path}: {key} has shape {array.shape}, where D4RL has {shape}")
        arrays[key] = array if rank == 2 else array.reshape(-1)
    n = len(arrays["observations"])
    require(n > 0, f"{path} holds no transitions")
    for key, array in arrays.items():
        require(len(array) == n, f"{path}: {key} has {len(array)} rows but observations has {n}")
        finite = array.dtype.kind != "f" or np.isfinite(array).all()
        require(finite, f"{path}: {key} holds NaN or inf values; the file is corrupt")
        flags = key not in ("terminals", "timeouts") or np.isin(array, (0, 1)).all()
        require(flags, f"{path}: {key} holds values other than 0 and 1; it flags episode ends")
    if derive_next:  # the next row's observation; a timeout's row, and the last, have none
        keep = ~arrays["timeouts"].astype(bool) & (np.arange(n) < n - 1)
        arrays["next_observations"] = np.roll(arrays["observations"], -1, axis=0)
        # the row before a dropped timeout ends its episode: D4RL's maze2d generator does not
        # advance s after a done step, so the row after it repeats it and shows no seam
        arrays["timeouts"] = np.roll(arrays["timeouts"], -1)
        arrays = {key: array[keep] for key, array in arrays.items()}
        require(keep.any(), f"{path} holds no transition with a next observation")
    same = arrays["observations"].shape == arrays["next_observations"].shape
    require(same, f"{path}: next_observations and observations have different shapes")
    dims, spec = arrays["observations"].shape[1:] + arrays["actions"].shape[1:], TASKS[task]
    sizes = f"{eval_env or task} has (obs, act) sizes {spec['dims']} but {path} has {dims}"
    require(dims == spec["dims"], f"{sizes}; name the file's task with --env or --eval-env")
    # What a file holds decides D4RL's frame (its name must agree): D4RL's maze2d positions are all
    # positive (the point mazes centre the maze at 0); its antmaze files lack next_observations.
    maze = "cells" in spec  # a point maze; its rewards: 1 at the goal, else 0 (D4RL's sparse files)
    d4rl = (arrays["observations"][:, :2] > 0).all() if maze else derive_next
    require(d4rl or not maze or name not in D4RL_FILES, f"{path} does not hold D4RL's {name}")
    dense = maze and not np.isin(arrays["rewards"], (0, 1)).all()  # D4RL's dense: exp(-distance)
    require(not dense, f"{path} pays rewards other than 0 and 1: take D4RL's sparse maze2d file")
    eval_env = "" if d4rl and "reset_cell" in spec else eval_env or spec["eval_env"]
    evaluation = spec | {"eval_env": eval_env}  # a maze's goal: FixedGoal's shift x, y and radius
    if d4rl and maze:
        # D4RL's maze2d frame to gymnasium-robotics': D4RL's position is the particle's offset from
        # (1.2, 1.2), cell (row, col) centred at (row + 1, col + 1) (D4RL's maze_model.py); the
        # point mazes centre the maze at 0, x along the columns, y up the rows. D4RL's relabelling
        # pays within 0.5 of the goal cell's index: (0.2, -0.2) from its centre in this frame.
        rows, cols, evaluation["goal"] = *spec["cells"], (0.2, -0.2, 0.5)
        for key in ("observations", "next_observations"):
            x, y, vx, vy = arrays[key].T
            arrays[key] = np.stack([y + 0.2 - (cols - 1) / 2, (rows - 1) / 2 - 0.2 - x, vy, -vx], 1)
        arrays["actions"] = arrays["actions"][:, ::-1] * np.array([1, -1], np.float32)
    obs, next_obs = arrays["observations"], arrays["next_observations"]
    # Episodes end at a terminal or a timeout (D4RL's qlearning_dataset drops timeout steps; we keep
    # those with a next observation), and where a row does not continue the one before (a seam,
    # such as the join of medium-expert's two parts: the implicit Q-learning code splits there too).
    flagged = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool))
    seams = np.flatnonzero(np.linalg.norm(obs[1:] - next_obs[:-1], axis=1) > 1e-6)
    ends = np.union1d(np.union1d(flagged + 1, seams + 1), [len(obs)])
    columns = [arrays[key].astype(np.float32) for key in D4RL_KEYS[:4]]
    again = f"--dataset-path {path} --eval-env {eval_env}" if dataset_path else f"--env {env}"
    return Dataset(name, task, eval_env, *columns, arrays["terminals"] > 0, ends, again, evaluation)


def normalized_score(spec: dict, episode_return: float) -> float:
    """D4RL's normalized score of the references in spec (Dataset.evaluation), 0 random to 100."""
    return 100.0 * (episode_return - spec["random"]) / (spec["expert"] - spec["random"])


# --- end copied block ---
# --- copied block: dwm-network (keep identical in every script) ---
def cosine_schedule(diffusion_steps: int, s: float = 0.008) -> torch.Tensor:
    """alpha_bar_k, k = 0..K, of the cosine schedule (Nichol & Dhariwal 2021, eq. 17)."""
    k = torch.arange(diffusion_steps + 1, dtype=torch.float64)
    f = torch.cos((k / diffusion_steps + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)])


def interpolate(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear map per dimension: x (N, D); xp, fp (D, M) increasing; clamped at ends."""
    xt = x.T.contiguous()  # (D, N)
    i = torch.searchsorted(xp, xt).clamp(1, xp.shape[1] - 1)
    x0, x1, f0, f1 = xp.gather(1, i - 1), xp.gather(1, i), fp.gather(1, i - 1), fp.gather(1, i)
    weight = ((xt - x0) / torch.where(x1 > x0, x1 - x0, torch.ones_like(x0))).clamp(0, 1)
    return (f0 + weight * (f1 - f0)).T


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.half = dim // 2

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        index = torch.arange(self.half, device=k.device)
        angles = k.float()[:, None] * torch.exp(-math.log(10000) * index / (self.half - 1))[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


def conv_block(in_channels: int, out_channels: int) -> nn.Sequential:
    """Temporal convolution, GroupNorm, Mish (Diffuser's Conv1dBlock)."""
    conv = nn.Conv1d(in_channels, out_channels, 5, padding=2)
    return nn.Sequential(OrderedDict(conv=conv, norm=nn.GroupNorm(8, out_channels), mish=nn.Mish()))


class ResidualBlock(nn.Module):
    """Two temporal convolutions, the condition's embedding added between them (paper App. A)."""

    def __init__(self, in_channels: int, out_channels: int, embed_dim: int):
        super().__init__()
        self.block1 = conv_block(in_channels, out_channels)
        self.block2 = conv_block(out_channels, out_channels)
        self.embed = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, out_channels))
        same = in_channels == out_channels
        self.skip = nn.Identity() if same else nn.Conv1d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        return self.block2(self.block1(x) + self.embed(embedding)[:, :, None]) + self.skip(x)


class TemporalUnet(nn.Module):
    """Noise predictor eps_theta(x_k, k, g, a_t): Decision Diffuser's temporal U-Net (paper App. A).

    The step k goes through a sinusoidal embedding and 2 linear layers, the RTG g and the action a_t
    through 3; the three embeddings are concatenated. Classifier-free guidance's null
    condition zeroes the RTG's embedding (as Decision Diffuser does); s_t and a_t are always given.
    """

    def __init__(self, transition_dim: int, act_dim: int, dim: int, dim_mults: tuple[int, ...]):
        super().__init__()

        def mlp(*head: nn.Module) -> nn.Sequential:  # the head, then two more layers
            return nn.Sequential(*head, nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

        self.step_mlp = mlp(SinusoidalEmbedding(dim))
        self.rtg_mlp = mlp(nn.Linear(1, dim), nn.Mish())
        self.action_mlp = mlp(nn.Linear(act_dim, dim), nn.Mish())
        widths, e = [transition_dim] + [dim * m for m in dim_mults], 3 * dim  # e: embedding width
        levels = list(itertools.pairwise(widths))
        self.downs = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):  # the window halves at every level but the last
            last = i == len(levels) - 1
            resample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            blocks = [ResidualBlock(c_in, c_out, e), ResidualBlock(c_out, c_out, e), resample]
            self.downs.append(nn.ModuleList(blocks))
        self.mids = nn.ModuleList([ResidualBlock(widths[-1], widths[-1], e) for _ in range(2)])
        self.ups = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):  # and doubles back, with the skip connections
            upsample = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            blocks = [ResidualBlock(2 * c_out, c_in, e), ResidualBlock(c_in, c_in, e), upsample]
            self.ups.append(nn.ModuleList(blocks))
        self.final = nn.Sequential(conv_block(dim, dim), nn.Conv1d(dim, transition_dim, 1))

    def forward(self, x, k, rtg, action, use_rtg):
        # x (batch, T, transition_dim); k (batch,); rtg, use_rtg (batch, 1); action (batch, act_dim)
        conditions = [self.step_mlp(k), use_rtg * self.rtg_mlp(rtg), self.action_mlp(action)]
        embedding = torch.cat(conditions, -1)
        h, skips = x.transpose(1, 2), []  # (batch, channels, T)
        for block1, block2, downsample in self.downs:
            h = block2(block1(h, embedding), embedding)
            skips.append(h)
            h = downsample(h)
        for block in self.mids:
            h = block(h, embedding)
        for block1, block2, upsample in self.ups:
            h = upsample(block2(block1(torch.cat([h, skips.pop()], 1), embedding), embedding))
        return self.final(h).transpose(1, 2)


class DiffusionWorldModel(nn.Module):
    """The U-Net, the noise schedule and the data's normalizers (so that `.to(device)` moves all).

    A window x is (batch, T, obs_dim + act_dim + 2); step h holds [s_{t+h}, a, r_{t+h}, d_{t+h}]:
    a = a_t at h = 0 and zero after (future actions are not modelled, paper App. A); d_{t+h} = 1
    once the episode has reached a true terminal (docs/decisions.md, "Episode ends"). States go to
    [-1, 1] by their marginal cumulative distribution function (CDF) or are standardized, rewards
    min-max to [-1, 1], d to -1 or 1; the U-Net's output is noise or x0 (config["prediction"]).
    """

    def __init__(self, config: dict):
        super().__init__()
        self.config, obs_dim, act_dim = config, config["obs_dim"], config["act_dim"]
        self.obs_dim, self.act_dim, self.horizon = obs_dim, act_dim, config["sequence_length"]
        transition_dim = self.transition_dim = obs_dim + act_dim + 2
        self.prediction, self.state_normalizer = config["prediction"], config["state_normalizer"]
        self.unet = TemporalUnet(transition_dim, act_dim, config["dim"], tuple(config["dim_mults"]))
        self.register_buffer("alpha_bar", cosine_schedule(config["diffusion_steps"]).float())
        # What sampling is given (s_t, a_t, zero future actions), inpainted every step (Alg. A.2).
        known = torch.zeros(self.horizon, transition_dim, dtype=torch.bool)
        known[0, : obs_dim + act_dim] = known[1:, obs_dim : obs_dim + act_dim] = True
        self.register_buffer("known", known)  # the loss's entries, by index (a mask would sync):
        self.register_buffer("unknown", (~known).flatten().nonzero()[:, 0], persistent=False)
        levels = torch.linspace(-1, 1, config["num_quantiles"]).expand(obs_dim, -1).contiguous()
        self.register_buffer("state_quantiles", torch.zeros_like(levels))
        self.register_buffer("quantile_levels", levels)
        self.register_buffer("state_mean", torch.zeros(obs_dim))
        self.register_buffer("state_std", torch.ones(obs_dim))
        self.register_buffer("reward_range", torch.zeros(2))
        # The training windows' range in the model's space, per entry: x0 estimates are clipped.
        self.register_buffer("x0_low", -torch.ones(transition_dim))
        self.register_buffer("x0_high", torch.ones(transition_dim))

    def normalize_states(self, states: torch.Tensor, inverse: bool = False) -> torch.Tensor:
        """States to the model's space (or back) by CDF (SynthER, Lu et al. 2023) or z-score."""
        if self.state_normalizer == "gaussian":
            mean, std = self.state_mean, self.state_std
            return states * std + mean if inverse else (states - mean) / std
        cdf = self.state_quantiles, self.quantile_levels  # the CDF's values at the data's quantiles
        flat = interpolate(states.reshape(-1, self.obs_dim), *(cdf[::-1] if inverse else cdf))
        return flat.reshape(states.shape)

    def unnormalize_states(self, states: torch.Tensor) -> torch.Tensor:
        return self.normalize_states(states, inverse=True)

    def unnormalize_rewards(self, rewards: torch.Tensor) -> torch.Tensor:
        low, high = self.reward_range
        return (rewards + 1) / 2 * (high - low) + low

    def known_values(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The known entries of x_k, (batch, T, transition_dim): s_t (in the model's space) and a_t
        at step 0, zeros elsewhere (no future action is ever shown). Training and sampling inpaint
        these."""
        values = states.new_zeros(len(states), self.horizon, self.transition_dim)
        values[:, 0, : self.obs_dim + self.act_dim] = torch.cat([states, actions], -1)
        return values

    def inpaint(self, x: torch.Tensor, known_values: torch.Tensor) -> torch.Tensor:
        return torch.where(self.known, known_values, x)

    def estimate_x0(self, x_k, output, alpha_bar) -> torch.Tensor:
        """x0 from the U-Net's output at x_k, clipped to the training data's range (Decision
        Diffuser's clip_denoised). Both readings are affine in the output: guidance mixes either."""
        if self.prediction == "epsilon":
            output = (x_k - (1 - alpha_bar).sqrt() * output) / alpha_bar.sqrt()
        return output.clamp(self.x0_low, self.x0_high)


def default_checkpoint_path(output_dir: str, dataset_name: str) -> Path:
    return Path(output_dir) / "dwm" / f"{dataset_name}.pt"


def load_dwm_checkpoint(path: Path, dataset: Dataset, device: torch.device) -> DiffusionWorldModel:
    """The DWM train_dwm.py wrote (its weights' average); one of other data or sizes is refused."""
    hint = f"`python train_dwm.py {dataset.flags}` (same --output-dir)"
    require(path.exists(), f"no DWM checkpoint at {path}; make it with {hint}")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
    except Exception as error:  # noqa: BLE001 - a corrupt file can fail in any unpickling step
        sys.exit(f"error: {path} is not a DWM checkpoint ({type(error).__name__}); retrain it")
    resume_state = f"{path} is the training state of --resume, not the DWM; use the .pt beside it"
    require("optimizer" not in checkpoint, resume_state)
    trained_on, name = config["dataset"], dataset.name
    require(trained_on == name, f"{path} was trained on {trained_on!r}, not {name!r}; retrain it")
    dims = (config["obs_dim"], config["act_dim"])
    data_dims = (dataset.observations.shape[1], dataset.actions.shape[1])
    sizes = f"{path} has (obs, act) sizes {dims}, the data {data_dims}; retrain it"
    require(dims == data_dims, sizes)
    model = DiffusionWorldModel(config).to(device)
    model.load_state_dict(checkpoint["model"])
    return model.eval().requires_grad_(False)


# --- end copied block ---
# --- copied block: dwm-sampler (keep identical in every script) ---
class Futures(NamedTuple):
    states: torch.Tensor  # (batch, T, obs_dim): s_t (given), s_hat_{t+1}, ..., s_hat_{t+T-1}
    rewards: torch.Tensor  # (batch, T): r_hat_t, ..., r_hat_{t+T-1}
    terminals: torch.Tensor  # (batch, T) bool: the episode has terminated at or before step t+h


def stride_schedule(diffusion_steps: int, sampling_steps: int) -> list[tuple[int, int]]:
    """N of the K steps, equally spaced with k_N = K (paper App. A, stride sampling as Nichol &
    Dhariwal): the pairs (k_i, k_{i-1}) from i = N down to 1, k_0 = 0 (where alpha_bar = 1)."""
    steps = torch.linspace(diffusion_steps, 1, sampling_steps).round().long().tolist()  # K, ..., 1
    return list(zip(steps, steps[1:] + [0]))


def posterior(x_k, x0, alpha_bar, alpha_bar_prev):
    """Mean and std of q(x_{k-1} | x_k, x0) over a strided step (paper Eq. A.2; Ho et al. eq. 7)."""
    beta = 1 - alpha_bar / alpha_bar_prev
    mean = alpha_bar_prev.sqrt() * beta * x0 + (1 - beta).sqrt() * (1 - alpha_bar_prev) * x_k
    return mean / (1 - alpha_bar), (beta * (1 - alpha_bar_prev) / (1 - alpha_bar)).sqrt()


@torch.no_grad()
def denoise(model, known_values, actions, rtg, guidance, sampling_steps, temperature):
    """The guided reverse process, (s_t, a_t) inpainted before and after every step (paper Alg.
    A.2). One network call per step gives the conditional and the null-RTG predictions together."""
    batch = len(known_values)
    x = model.inpaint(torch.randn_like(known_values), known_values)  # x_K ~ N(0, I)
    actions2, rtg2 = actions.repeat(2, 1), rtg.reshape(-1, 1).repeat(2, 1)
    use_rtg = (torch.arange(2 * batch, device=x.device) < batch).float()[:, None]  # no copy
    for k, k_previous in stride_schedule(len(model.alpha_bar) - 1, sampling_steps):
        alpha_bar, alpha_bar_prev = model.alpha_bar[k], model.alpha_bar[k_previous]
        step = torch.full((2 * batch,), k, device=x.device)
        conditional, null = model.unet(x.repeat(2, 1, 1), step, rtg2, actions2, use_rtg).chunk(2)
        output = guidance * conditional + (1 - guidance) * null  # classifier-free guidance, omega
        mean, std = posterior(x, model.estimate_x0(x, output, alpha_bar), alpha_bar, alpha_bar_prev)
        x = model.inpaint(mean + temperature * std * torch.randn_like(x), known_values)  # alpha < 1
    return x


def sample_futures(model, states, actions, rtg, guidance, sampling_steps=3, temperature=0.5):
    """Sample r_t, s_{t+1}, r_{t+1}, ..., s_{t+T-1}, r_{t+T-1} given (s_t, a_t) and an RTG (Alg. 2).

    states (batch, obs_dim), actions (batch, act_dim) and the Futures in dataset units; rtg (batch,)
    already divided by the RTG scale.
    """
    known_values = model.known_values(model.normalize_states(states), actions)
    x = denoise(model, known_values, actions, rtg, guidance, sampling_steps, temperature)
    future_states = model.unnormalize_states(x[:, 1:, : model.obs_dim])
    terminated = torch.cummax(x[..., -1] > 0, dim=1).values  # once terminated, always terminated
    rewards = model.unnormalize_rewards(x[..., -2])
    return Futures(torch.cat([states[:, None], future_states], 1), rewards, terminated)


# --- end copied block ---
# --- copied block: run-utilities (keep identical in every script) ---
def require(ok: bool, message: str) -> None:
    """Stop with a one-line error: a bad input is never a traceback."""
    if not ok:
        sys.exit(f"error: {message}")


def check_args(args, intervals: dict[str, str]) -> None:
    """Refuse a flag that makes no sense before any data is read or file written. `intervals` gives
    each numeric flag's range ("[" includes the end, "(" excludes it); None means a default."""
    for name, interval in (intervals | {"seed": "[0, 4294967295]"}).items():  # numpy seeds: 32 bits
        value = getattr(args, name)
        if value is not None:
            low, high = (float(end) for end in interval[1:-1].split(","))
            ends = value == low and interval[0] == "[" or value == high and interval[-1] == "]"
            inside = (low < value < high or ends) and math.isfinite(value)
            require(inside, f"--{name.replace('_', '-')} must be in {interval}, got {value}")
    if not args.exp_name or os.sep in args.exp_name:
        sys.exit(f"error: --exp-name {args.exp_name!r} must be a non-empty name without {os.sep!r}")
    for flag in ("output-dir", "data-dir"):
        folder = Path(getattr(args, flag.replace("-", "_"))).expanduser().absolute()
        existing = next(path for path in (folder, *folder.parents) if path.exists())
        usable = existing.is_dir() and os.access(existing, os.W_OK)
        require(usable, f"--{flag} {folder}: cannot make a folder under {existing}")
    if args.track:
        wandb = importlib.util.find_spec("wandb") is not None
        require(wandb, "--track logs to wandb, which is not installed; pip install wandb")
        require(bool(args.wandb_project_name), "--track needs a non-empty --wandb-project-name")


def resolve_device(choice: str) -> torch.device:
    cuda = torch.cuda.is_available()
    require(choice != "cuda" or cuda, "--device cuda, but no CUDA device is here; use cpu or auto")
    return torch.device("cuda" if choice == "cuda" or choice == "auto" and cuda else "cpu")


def save_atomically(payload: dict, path: Path) -> None:
    """Write a temporary file beside `path`, then rename it: an interrupted run leaves no half file.
    A `.json` path gets JSON (results, reports), any other torch.save (checkpoints, policies)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as out:
            if path.suffix == ".json":
                out.write(json.dumps(payload, indent=2).encode())
            else:
                torch.save(payload, out)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


# --- end copied block ---
# --- copied block: target-watch (keep identical in every script) ---
class TargetWatch:
    """Clips TD targets to the data's feasible returns (the bound) and watches raw ones (the alarm).

    Every discounted return of the data's rewards is in [min(r_min, 0), max(r_max, 0)] / (1 - gamma)
    (0 as an episode may end at any step): a target outside it is the critic extrapolating where the
    data has no state (in Diffusion-MVE: at the imagined s_hat_{t+H}). The alarm reads the targets
    before the clip (after it their mean could never leave the range). A target counts as outside
    beyond the range by more than one step's reward span, max(r_max, 0) - min(r_min, 0) (less is one
    transition's noise: a sparse-reward critic near 0 puts half its targets a little below 0). Per
    window it says WARNING when over 1% of the raw targets lie outside (the bound changes what the
    critic learns) or their mean is above the data's best discounted return-to-go (no value averaged
    over the data's states should be: an unbounded walker2d run crossed it long before the range's
    top); DIVERGED when the raw mean leaves the range by more than that span.
    """

    def __init__(self, rewards: torch.Tensor, episode_ends: np.ndarray, gamma: float, bound: bool):
        self.low = min(rewards.min().item(), 0.0) / (1 - gamma)
        self.high = max(rewards.max().item(), 0.0) / (1 - gamma)
        self.tolerance = (self.high - self.low) * (1 - gamma)  # one step's reward span
        values, last_steps = rewards.tolist(), set((episode_ends - 1).tolist())
        running, self.data_return_max = 0.0, -math.inf
        for t in reversed(range(len(values))):  # g_t = r_t + gamma g_{t+1}, within each episode
            running = values[t] + (0.0 if t in last_steps else gamma * running)
            self.data_return_max = max(self.data_return_max, running)
        self.bound, self.warned_at, self.diverged_at, self.warning = bound, None, None, ""
        self.sums = torch.zeros(2, 2, device=rewards.device)  # (window, run) x (mean, outside)
        self.batches, self.last = [0, 0], (math.nan, math.nan)

    def __call__(self, target: torch.Tensor) -> torch.Tensor:
        """Record a batch of raw targets; return them clipped to the range with the bound on."""
        beyond = (self.low - target).clamp(min=0) + (target - self.high).clamp(min=0)
        outside = (beyond > self.tolerance).float().mean()
        self.sums += torch.stack([target.mean(), outside])
        self.batches = [self.batches[0] + 1, self.batches[1] + 1]
        return target.clamp(self.low, self.high) if self.bound else target

    def check(self, iteration: int) -> tuple[float, float]:
        """The raw mean target and the share outside the range since the last check."""
        if self.batches[0]:
            self.last = mean, outside = tuple((self.sums[0] / self.batches[0]).tolist())
            self.sums[0], self.batches[0] = 0.0, 0
            if self.warned_at is None and (outside > 0.01 or mean > self.data_return_max):
                self.warned_at, best = iteration, self.data_return_max
                self.warning = f"{outside:.1%} of raw targets outside the range, raw mean"
                self.warning += f" {mean:.1f} (the data's best return {best:.1f})"
            inside = self.low - self.tolerance <= mean <= self.high + self.tolerance
            if self.diverged_at is None and not inside:
                self.diverged_at = iteration
        return self.last

    def level(self) -> int:
        """The alarm for tensorboard: 0 quiet, 1 warned, 2 diverged."""
        return 2 if self.diverged_at is not None else int(self.warned_at is not None)

    def alarm(self) -> str:
        """What the progress line says once the alarm has gone off."""
        text = f" | WARNING at {self.warned_at}: {self.warning}" * (self.warned_at is not None)
        if self.diverged_at is not None:
            text += f" | DIVERGED at {self.diverged_at}: raw mean target left"
            text += f" [{self.low:.1f}, {self.high:.1f}]"
        return text

    def report(self) -> dict:
        mean, outside = (self.sums[1] / max(self.batches[1], 1)).tolist()  # over the run, raw
        return {"mean_raw_target": mean, "target_outside_fraction": outside,
                "target_bound": self.bound, "feasible_target_range": [self.low, self.high],
                "target_tolerance": self.tolerance, "data_return_max": self.data_return_max,
                "warned": self.warned_at is not None, "diverged": self.diverged_at is not None,
                "warned_at": self.warned_at, "diverged_at": self.diverged_at}  # fmt: skip


# --- end copied block ---
# --- copied block: rollout-cache (keep identical in every script) ---
@torch.random.fork_rng()  # the run's random state put back: it draws the same, cache or not
def rollout_cache(rollout, data: Transitions, checkpoint: Path, key: dict, args) -> tuple:
    """M futures per pair for Diffusion-MVE to reuse (the rollout cache). A DWM future depends on
    (s_t, a_t, g_eval) alone, never on the policy (paper Sec. 4.2; only the bootstrap at s_hat_{t+H}
    needs the networks): one file, named by a hash of the checkpoint's bytes, the pairs and `key`
    (what else decides them), serves every run of it, rollout's per-pair tensors as (N, M, ...)."""
    device, num_pairs, m = data.rewards.device, len(data.rewards), args.futures_per_pair
    parts = [checkpoint.read_bytes(), json.dumps(key | {"M": m}, sort_keys=True).encode()]
    digest = hashlib.sha256(b"".join(parts + [x.cpu().numpy().tobytes() for x in data])).hexdigest()
    sampler = f"{device.type}-{args.cache_batch_size}"  # they change the samples too, not the seed
    path = Path(args.output_dir) / "rollout_cache" / f"{checkpoint.stem}-{digest[:16]}-{sampler}.pt"
    start, source, one = time.time(), "sampled", rollout(Transitions(*(x[:1] for x in data)))
    needed = 2 * num_pairs * m * sum(x.nbytes for x in one)  # the chunks, then their concatenation
    meminfo = Path("/proc/meminfo").read_text().split() if Path("/proc/meminfo").exists() else []
    # the GPU's free memory, or Linux's MemAvailable (free and reclaimable); unchecked without it
    free = int(meminfo[meminfo.index("MemAvailable:") + 1]) * 1024 if meminfo else math.inf
    free = torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else free
    size = f"needs {needed / 2**30:.2f} GiB and {device} has {free / 2**30:.1f} GiB free"
    require(needed <= free, f"the rollout cache of --futures-per-pair {m} {size}; lower it, or 0")
    try:  # a file cut short (a full disk, a copy that stopped) is sampled again, never half read
        saved = torch.load(path, device, weights_only=True) if path.exists() else {}
        chunks, earlier = saved.get("chunks", []), saved.get("seconds", 0.0)  # none: another format
    except Exception as error:  # noqa: BLE001 - a broken zip fails in any unpickling step
        print(f"warning: the rollout cache {path} cannot be read ({error}); sampling it again")
        chunks, earlier, source = [], 0.0, "sampled again"
    batches = torch.arange(num_pairs, device=device).split(args.cache_batch_size // m or 1)
    source, start = ("loaded", start) if len(chunks) == len(batches) else (source, start - earlier)
    for index in batches[len(chunks) :]:  # a build cut short goes on after its last saved chunk
        torch.manual_seed(int(digest[:15], 16) + len(chunks))  # a seed per chunk: resumes exactly
        chunks += [tuple(rollout(Transitions(*(x[index].repeat_interleave(m, 0) for x in data))))]
        print(f"\rcaching futures: {index[-1] + 1}/{num_pairs} pairs", end="")
        if len(chunks) % 100 == 0 or len(chunks) == len(batches):  # to disk every 100 chunks
            saved = {"key": key | {"M": m}, "chunks": chunks, "seconds": time.time() - start}
            save_atomically(saved, path)
    futures = [torch.cat(pieces).unflatten(0, (num_pairs, m)) for pieces in zip(*chunks)]
    print(f"\r{source} {m} futures per pair in {time.time() - start:.1f} s ({size}): {path}")
    return tuple(futures), {"path": str(path), "source": source, "seconds": time.time() - start}


# --- end copied block ---
# --- copied block: evaluation (keep identical in every script) ---
NO_ANTMAZE_ENV = "D4RL's antmaze file has no evaluation env here: its ant needs mujoco-py and gym \
0.x (AntMaze_UMaze-v5 is another ant: Minari's D4RL/antmaze/umaze-v1); train_dwm.py trains on it"


def make_eval_envs(spec: dict, num_envs: int) -> gym.vector.VectorEnv:
    """The envs of spec (Dataset.evaluation): a MuJoCo task as gymnasium has it, or a maze as D4RL
    evaluates it (the goal fixed; the point goes on at it, the ant starts at its reset cell, stops
    there), its observation the data's: the point's [x, y, vx, vy], the ant's x, y, 27 more (29)."""
    if "goal_cell" not in spec:
        with warnings.catch_warnings():  # gymnasium calls v4 out of date at every make; for D4RL's
            # v2 data it is the right env, the MuJoCo model of D4RL's gym v3 (TASKS)
            warnings.filterwarnings("ignore", ".*-v4 is out of date", DeprecationWarning)
            return gym.make_vec(spec["eval_env"], num_envs=num_envs, vectorization_mode="sync")
    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a note on its Adroit envs
        import gymnasium_robotics  # registers the mazes (imported only where a maze is evaluated)
    gym.register_envs(gymnasium_robotics)
    maze_map = [list(row) for row in gym.spec(spec["eval_env"]).kwargs["maze_map"]]
    ant = "reset_cell" in spec  # from its reset cell; v5 adds contact forces to Minari's 27 numbers
    for (row, col), letter in [(spec["goal_cell"], "g")] + [(spec.get("reset_cell"), "r")] * ant:
        maze_map[row][col] = letter
    return gym.make_vec(spec["eval_env"], num_envs=num_envs, vectorization_mode="sync",
                        wrappers=[lambda env: FixedGoal(env, spec)], maze_map=maze_map,
                        continuing_task=True, reset_target=False,
                        **({"include_cfrc_ext_in_observation": False} if ant else {}))  # fmt: skip


class FixedGoal(gym.Wrapper):
    """The maze as the data has it: its observation (the ant's x, y, achieved_goal, first) and
    D4RL's evaluation goal, fixed where the data pays (gymnasium-robotics jitters it at each reset):
    a reward of 1 where a step ends within its radius. The ant's episode ends there (D4RL's)."""

    def __init__(self, env: gym.Env, spec: dict):  # spec["goal"]: (shift x, shift y, radius)
        keys = ["achieved_goal"] * ("reset_cell" in spec) + ["observation"]
        super().__init__(gym.wrappers.FlattenObservation(gym.wrappers.FilterObservation(env, keys)))
        *shift, self.radius = spec.get("goal", (0.0, 0.0, 0.45))  # our builds': the cell's centre
        self.goal = env.unwrapped.maze.cell_rowcol_to_xy(np.array(spec["goal_cell"])) + shift
        self.stops = "reset_cell" in spec  # the ant: D4RL's antmaze episode ends at the goal

    def step(self, action):
        observation, _, terminated, truncated, info = self.env.step(action)
        reward = float(np.linalg.norm(observation[:2] - self.goal) <= self.radius)
        return observation, reward, terminated or (self.stops and reward > 0), truncated, info


def evaluate(actor, spec: dict, episodes: int, seed: int, obs_mean, obs_std) -> np.ndarray:
    """Returns of `episodes` episodes of the deterministic policy on the envs of spec (the data's
    evaluation), side by side: episode i is reset with seed + i; a finished episode's env resets
    itself on its next step, and what it does after that no longer counts."""
    envs = make_eval_envs(spec, episodes)
    obs, _ = envs.reset(seed=seed)
    returns, done = np.zeros(episodes), np.zeros(episodes, dtype=bool)
    while not done.all():
        with torch.no_grad():
            obs_tensor = torch.as_tensor(obs, dtype=torch.float32, device=obs_mean.device)
            actions = actor((obs_tensor - obs_mean) / obs_std).cpu().numpy()
        obs, rewards, terminations, truncations, _ = envs.step(actions)
        returns += np.where(done, 0.0, rewards)
        done |= terminations | truncations
    envs.close()
    return returns


# --- end copied block ---
# --- copied block: resume (keep identical in every script) ---
def save_training_state(run_dir: Path, args, parts: dict, progress: dict) -> None:
    """resume.pt beside policy.pt after each evaluation: the flags, `progress` (the results, the
    clocks), each part's state (a plain object's, the target watch's, its attributes) and torch's
    random states, CUDA's where used (the runs draw from no other: numpy's and Python's are seeded
    at the start and left alone)."""
    states = {name: part.state_dict() if hasattr(part, "state_dict") else vars(part)
              for name, part in parts.items()}  # fmt: skip
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else []
    run = {"flags": vars(args) | {"resume": False}, "random_states": (torch.get_rng_state(), cuda)}
    save_atomically(progress | states | run, run_dir / "resume.pt")


def start_run(args, prefix: str, parts: dict, device: torch.device) -> tuple[Path, dict]:
    """A new run folder, {output-dir}/{prefix}__{unix time}, or with --resume the newest {prefix}__*
    there, its parts and random states put back if the same flags made it (a finished one stops)."""
    if not args.resume:
        new = {"iterations_done": 0, "evaluations": [], "train_time": 0.0, "wall_time_s": 0.0,
               "cpu_time_s": 0.0}  # fmt: skip
        return Path(args.output_dir) / f"{prefix}__{int(time.time())}", new
    paths = sorted(Path(args.output_dir).glob(f"{prefix}__*/resume.pt"), key=os.path.getmtime)
    require(bool(paths), f"--resume but no run {prefix}__* in {args.output_dir}; start anew")
    run_dir, state = paths[-1].parent, torch.load(paths[-1], device, weights_only=True)
    differ = [f"--{flag.replace('_', '-')} {value}" for flag, value in state["flags"].items()
              if flag != "resume" and vars(args).get(flag, value) != value]  # fmt: skip
    require(not differ, f"{run_dir} was made with {', '.join(differ)}; give those or drop --resume")
    if state["iterations_done"] >= args.num_iterations:
        print(f"{run_dir} has run its {args.num_iterations} iterations: finished")
        sys.exit(0)
    for name, part in parts.items():  # a plain object (the target watch) by its attributes
        getattr(part, "load_state_dict", vars(part).update)(state[name])
    torch_rng, cuda_rng = state["random_states"]
    torch.set_rng_state(torch_rng.cpu())  # loaded onto the device; a generator's is on the CPU
    if cuda_rng and device.type == "cuda":  # a CPU run resumed on CUDA keeps its CUDA seeding
        torch.cuda.set_rng_state_all([generator.cpu() for generator in cuda_rng])
    print(f"resuming {run_dir} from iteration {state['iterations_done']}")
    return run_dir, state


# --- end copied block ---


if __name__ == "__main__":
    main(tyro.cli(Args))
