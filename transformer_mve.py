"""T-TD3BC / T-IQL / T-PQL: Diffusion-MVE with a Transformer world model in place of the DWM.

The paper's ablation "Diffusion Model v.s. Transformer" (Sec. 5.4, App. "Algorithm with
Transformer-based World Model"): a causal Transformer in the style of Decision Transformer (DT) and
Online DT (ODT) predicts the future state-reward sequence of a Diffusion World Model (DWM) from
(s_t, a_t) and a target RTG (return-to-go), but one step at a time. Its reinforcement learning (RL)
side is the paper's DWM methods', so that only the world model differs: Diffusion-MVE, the H-step
target of model-based value expansion (MVE) over the world model's futures (Def. 4.1), DWM-IQL's
lambda-return, DWM-PQL's penalty. The learners: TD3+BC, TD3 (twin delayed deep deterministic policy
gradient) with a behavior cloning (BC) term in the actor's loss; implicit Q-learning (IQL); and
pessimistic Q-learning (PQL), IQL with a mean squared error (MSE) value loss and rewards penalized
by the spread of m futures. `benchmarks/prediction_error.py` gives the model's per-step prediction
error on the held-out windows of the DWM's (paper App. E).

    python transformer_mve.py --env hopper-medium-v2 --algo td3bc --horizon 5
    python transformer_mve.py --env hopper-medium-v2 --holdout-fraction 0.05 --model-only

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; `TransformerWorldModel`, `sample_futures`, the
targets (`# ALGO LOGIC`); `main`, the model's training and the loop; then the copied blocks: data,
utilities, training windows, the target watch (the bound on every temporal-difference (TD) target,
and its alarm), the rollout cache, evaluation, resume."""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib.util
import io
import json
import math
import os
import random
import sys
import tempfile
import time
import urllib.request
import warnings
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
    exp_name: str = "transformer_mve"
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
    """root folder of run directories; Transformer checkpoints go to {output-dir}/transformer"""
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
    holdout_fraction: float = 0.0
    """fraction of episodes the Transformer does not train on (the same ones as the DWM's)"""
    # --- the Transformer world model (paper App., after ODT) ---
    model_checkpoint: str | None = None
    """the Transformer, trained here when missing (None: {output-dir}/transformer/{dataset}.pt)"""
    preset: Literal["paper", "small"] = "paper"
    """`paper`: embedding size 512 (ODT's); `small`: 128, for a CPU; both 4 layers, 4 heads"""
    sequence_length: int = 8
    """T, steps of a training window: the DWM's, so that both models learn the same windows"""
    model_iterations: int = 100_000
    """training iterations (DT's 10 x 10,000; decisions.md, "Transformer world model")"""
    model_batch_size: int = 256
    """windows per Transformer batch (ODT's value)"""
    model_learning_rate: float = 1e-4
    """peak AdamW learning rate of the Transformer (ODT's value)"""
    weight_decay: float = 5e-4
    """AdamW weight decay of the Transformer (ODT's value)"""
    warmup_steps: int = 10_000
    """linear learning-rate warmup of the Transformer (ODT's value)"""
    dropout: float = 0.1
    """dropout of the Transformer (ODT's value)"""
    grad_clip: float = 0.25
    """gradient-norm clip of the Transformer (ODT's value)"""
    model_only: bool = False
    """train (or find) the Transformer and stop (the first stage of a sweep)"""
    # --- Diffusion-MVE with the Transformer's futures (paper Alg. 2, App. D.3) ---
    algo: Literal["td3bc", "iql", "pql"] = "td3bc"
    """T-TD3BC, T-IQL or T-PQL"""
    horizon: int = 5
    """H, imagined steps in the target, 1 <= H < T (the paper searches 1, 3, 5, 7)"""
    rtg: float | None = None
    """the RTG the Transformer is conditioned on, over the RTG scale (None: DT's target return)"""
    futures_per_pair: int = 0
    """M > 0: M futures per pair, sampled once into {output-dir}/rollout_cache; 0: each iteration"""
    cache_batch_size: int = 4096
    """futures per Transformer rollout while the cache is built (on a GPU: as many as fit)"""
    lam: float = 0.95
    """T-IQL: lambda of the lambda-return (paper App. E); 1: the plain Diffusion-MVE target"""
    num_samples: int = 4
    """T-PQL: m, futures per pair for the uncertainty penalty (MOReL's ensemble size, as DWM-PQL)"""
    kappa: float = 0.1
    """T-PQL: pessimism coefficient of the penalty (the paper searches 0.01, 0.1, 1.0)"""
    # --- offline RL (paper App. D, Table D.1) ---
    num_iterations: int = 500_000
    """RL iterations (paper: 5e5 for DWM methods)"""
    batch_size: int = 128
    """dataset pairs per iteration (the paper's value)"""
    gamma: float = 0.99
    """discount (the paper's value)"""
    learning_rate: float = 3e-4
    """Adam learning rate of the actor, the critics and the value network (the paper's value)"""
    tau: float = 0.005
    """target networks' exponential moving average (EMA) rate (the paper's w)"""
    policy_noise: float = 0.2
    """TD3+BC: std of the target policy's smoothing noise (the paper's value)"""
    noise_clip: float = 0.5
    """TD3+BC: clip C of the target policy's smoothing noise (the paper's value)"""
    policy_frequency: int = 2
    """TD3+BC: actor and target updates every this many iterations (the paper's value)"""
    alpha: float = 2.5
    """TD3+BC: alpha, lambda = alpha / mean |Q| (the paper's value)"""
    expectile: float = 0.7
    """IQL: expectile of the value loss (the paper's tau); PQL uses an MSE value loss"""
    beta: float = 3.0
    """IQL and PQL: inverse temperature of the advantage weights (the paper's value)"""
    max_weight: float = 100.0
    """IQL and PQL: clip of the advantage weights (the paper's value)"""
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
    "holdout_fraction": "[0, 1)", "sequence_length": "[2, inf)", "model_iterations": "[1, inf)",
    "model_batch_size": "[1, inf)", "model_learning_rate": "(0, inf)", "weight_decay": "[0, inf)",
    "warmup_steps": "[1, inf)", "dropout": "[0, 1)", "grad_clip": "(0, inf)", "horizon": "[1, inf)",
    "rtg": "(-inf, inf)", "futures_per_pair": "[0, inf)", "cache_batch_size": "[1, inf)",
    "lam": "[0, 1]", "num_samples": "[2, inf)", "kappa": "[0, inf)", "num_iterations": "[1, inf)",
    "batch_size": "[1, inf)", "gamma": "[0, 1)", "learning_rate": "(0, inf)", "tau": "(0, 1]",
    "policy_noise": "[0, inf)", "noise_clip": "[0, inf)", "policy_frequency": "[1, inf)",
    "alpha": "[0, inf)", "expectile": "(0, 1)", "beta": "[0, inf)", "max_weight": "(0, inf)",
    "eval_every": "[1, inf)", "eval_episodes": "[1, inf)", "log_every": "[1, inf)",
}  # fmt: skip


# ALGO LOGIC: Transformer-MVE (paper App. "Algorithm with Transformer-based World Model"); the
# copied blocks after `main` are the infrastructure.

# The embedding size of each --preset; 4 layers and 4 heads in both (paper App., after ODT).
PRESETS = {"paper": 512, "small": 128}
# Decision Transformer's target returns, over the RTG scale as the paper takes them (App.); for the
# mazes, which DT did not run, their expert's return (the waypoint controller's), as DT's are.
DEFAULT_RTG = {"hopper": 3600.0, "walker2d": 5000.0, "halfcheetah": 6000.0}


class Transitions(NamedTuple):
    """The dataset's transitions, on the device."""

    observations: torch.Tensor  # (N, obs_dim), dataset units (the Transformer's input)
    actions: torch.Tensor  # (N, act_dim)
    rewards: torch.Tensor  # (N,)
    next_observations: torch.Tensor  # (N, obs_dim)
    continues: torch.Tensor  # (N,) 0 where the transition ends in a true terminal, else 1


class Futures(NamedTuple):
    states: torch.Tensor  # (batch, H + 1, obs_dim): s_t (given), s_hat_{t+1}, ..., s_hat_{t+H}
    rewards: torch.Tensor  # (batch, H): r_hat_t, ..., r_hat_{t+H-1}, dataset units
    terminals: torch.Tensor  # (batch, H) bool: the episode has terminated at or before step t+h


class TransformerWorldModel(nn.Module):
    """p(r_t, d_t, s_{t+1}, r_{t+1}, ... | s_t, a_t, g): a causal Transformer over DT's tokens.
    Step h of a window gives four tokens, (R_{t+h}, s_{t+h}, a_{t+h}, (r_{t+h}, d_{t+h})): the RTG,
    the state, the action, which is a_t at h = 0 and zero after (paper App.: "all the actions except
    for the first one are masked out as zeros"), and the reward with the DWM's terminal flag d. Each
    has its own linear embedding plus a learned embedding of h, then a LayerNorm (DT and ODT). As
    ODT predicts the next state from the action's token, the output at a_{t+h} gives a Gaussian over
    (s_{t+h+1} - s_{t+h}, r_{t+h}) in standardized units and the logit of d_{t+h} (decisions.md,
    "Transformer world model": T-PQL needs the spread of several samples, Diffusion-MVE the
    terminal flag that the DWM models)."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        obs_dim, act_dim, dim = config["obs_dim"], config["act_dim"], config["embed_dim"]
        self.obs_dim, self.act_dim, self.horizon = obs_dim, act_dim, config["sequence_length"]
        self.embed_rtg, self.embed_state = nn.Linear(1, dim), nn.Linear(obs_dim, dim)
        self.embed_action, self.embed_reward = nn.Linear(act_dim, dim), nn.Linear(2, dim)
        self.embed_step, self.embed_norm = nn.Embedding(self.horizon, dim), nn.LayerNorm(dim)
        # GPT-2's pre-LayerNorm block, with ODT's ReLU
        layer = nn.TransformerEncoderLayer(dim, config["heads"], 4 * dim, config["dropout"],
                                           "relu", batch_first=True, norm_first=True)  # fmt: skip
        self.transformer = nn.TransformerEncoder(layer, config["layers"], nn.LayerNorm(dim),
                                                 enable_nested_tensor=False)  # fmt: skip
        self.head = nn.Linear(dim, 2 * (obs_dim + 1) + 1)
        self.register_buffer("state_mean", torch.zeros(obs_dim))
        self.register_buffer("state_std", torch.ones(obs_dim))
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    def normalize_states(self, states: torch.Tensor) -> torch.Tensor:
        return (states - self.state_mean) / self.state_std

    def unnormalize_states(self, states: torch.Tensor) -> torch.Tensor:
        return states * self.state_std + self.state_mean

    def normalize_rewards(self, rewards: torch.Tensor) -> torch.Tensor:
        return (rewards - self.reward_mean) / self.reward_std

    def unnormalize_rewards(self, rewards: torch.Tensor) -> torch.Tensor:
        return rewards * self.reward_std + self.reward_mean

    def forward(self, rtg, states, first_action, rewards, terminated):
        """Predictions at every step's action token, each from the tokens up to it (a causal mask).
        rtg (batch, L) over the RTG scale; states (batch, L, obs_dim) standardized; first_action
        (batch, act_dim) is a_t, the only action shown; rewards (batch, L) standardized and
        terminated (batch, L) as 0 or 1 (the last step's are not read by its own prediction).
        Returns the mean and log-std of (s_{t+h+1} - s_{t+h}, r_{t+h}) (batch, L, obs_dim + 1), and
        the logit of d_{t+h}, (batch, L)."""
        batch, length = rtg.shape
        actions = first_action.new_zeros(batch, length, self.act_dim)
        actions[:, 0] = first_action  # a_t, then zeros: the same input in training and in rollouts
        flags = torch.stack([rewards, terminated], dim=-1)
        embedded = [self.embed_rtg(rtg[..., None]), self.embed_state(states),
                    self.embed_action(actions), self.embed_reward(flags)]  # fmt: skip
        step = self.embed_step(torch.arange(length, device=rtg.device))[None, :, None]
        tokens = torch.stack(embedded, dim=2) + step  # (batch, L, 4, dim)
        tokens = self.embed_norm(tokens.reshape(batch, 4 * length, -1))  # R, s, a, r of step 0, ...
        mask = nn.Transformer.generate_square_subsequent_mask(4 * length, device=rtg.device)
        hidden = self.transformer(tokens, mask=mask, is_causal=True).reshape(batch, length, 4, -1)
        mean, log_std, logit = self.head(hidden[:, :, 2]).split([self.obs_dim + 1] * 2 + [1], -1)
        return mean, log_std.clamp(-10, 2), logit.squeeze(-1)


def world_model_loss(model: TransformerWorldModel, window: dict[str, torch.Tensor]) -> torch.Tensor:
    """Gaussian negative log-likelihood of (s_{t+h+1} - s_{t+h}, r_{t+h}) and binary cross-entropy
    of d_{t+h} at every step, teacher forced (paper App.: "state and reward prediction loss", not
    DT's action loss). window: "rtg" (batch, T), "states" (batch, T, obs_dim), "actions" (batch, T,
    act_dim), "rewards" (batch, T), "terminated" (batch, T), dataset units. Only a_t enters, as in
    `sample_futures`; the window's last step has no next state, so it trains the reward and the flag
    alone."""
    states = model.normalize_states(window["states"])
    rewards = model.normalize_rewards(window["rewards"])
    terminated = window["terminated"].float()
    first_action = window["actions"][:, 0]
    mean, log_std, logit = model(window["rtg"], states, first_action, rewards, terminated)
    next_states = torch.cat([states[:, 1:], states[:, -1:]], dim=1)  # the last is masked below
    target = torch.cat([next_states - states, rewards[..., None]], dim=-1)  # (batch, T, obs + 1)
    known = torch.ones_like(target)
    known[:, -1, :-1] = 0
    nll = (0.5 * ((target - mean) / log_std.exp()).pow(2) + log_std) * known  # -log N + constant
    return nll.sum() / known.sum() + F.binary_cross_entropy_with_logits(logit, terminated)


def next_rtg(rtg: torch.Tensor, reward: torch.Tensor, rtg_scale: float) -> torch.Tensor:
    """Decision Transformer's return-to-go after a step, R_{t+1} = R_t - r_t, over the RTG scale."""
    return rtg - reward / rtg_scale


@torch.no_grad()
def sample_futures(model: TransformerWorldModel, states, actions, rtg, horizon: int) -> Futures:
    """Roll the Transformer out H steps from (s_t, a_t) and a target RTG, one step per call (App.).
    At step h it reads every token up to a_{t+h} (zero for h > 0) and samples r_hat_{t+h}, d_{t+h}
    and s_hat_{t+h+1}, the inputs of step h + 1 with R_{t+h+1} = R_{t+h} - r_hat_{t+h}: its own
    predictions feed the next ones, which is where an autoregressive model compounds its errors.
    states (batch, obs_dim) and actions (batch, act_dim) in dataset units, rtg (batch,) scaled."""
    placeholder = states.new_zeros(len(states))  # the step's own reward token, not read
    rtgs, future, rewards, terminated = [rtg], [model.normalize_states(states)], [], []
    for h in range(horizon):
        mean, log_std, logit = model(torch.stack(rtgs, 1), torch.stack(future, 1), actions,
                                     torch.stack(rewards + [placeholder], 1),
                                     torch.stack(terminated + [placeholder], 1))  # fmt: skip
        sample = mean[:, h] + log_std[:, h].exp() * torch.randn_like(mean[:, h])
        future.append(future[-1] + sample[:, :-1])
        rewards.append(sample[:, -1])
        ended = (logit[:, h] > 0).float()
        terminated.append(torch.maximum(terminated[-1], ended) if terminated else ended)  # stays
        reward = model.unnormalize_rewards(sample[:, -1])
        rtgs.append(next_rtg(rtgs[-1], reward, model.config["rtg_scale"]))
    future_states = model.unnormalize_states(torch.stack(future[1:], 1))
    return Futures(torch.cat([states[:, None], future_states], 1),
                   model.unnormalize_rewards(torch.stack(rewards, 1)),
                   torch.stack(terminated, 1).bool())  # fmt: skip


def window_batch(steps: dict, starts: np.ndarray, length: int) -> dict:
    """The windows that begin at rows `starts` of the step table (on the device: one copy, the
    starts'), as `world_model_loss` reads."""
    device = steps["states"].device
    rows = torch.as_tensor(starts, device=device)[:, None] + torch.arange(length, device=device)
    return {name: column[rows] for name, column in steps.items()}  # (batch, T, ...)


def train_world_model(dataset: Dataset, windows: Windows, train, heldout, args: Args, device):
    """Fit the Transformer to the training windows with ODT's optimizer settings (AdamW for its
    LAMB; decisions.md, "Transformer world model")."""
    config = {"dataset": dataset.name, "obs_dim": dataset.observations.shape[1],
              "act_dim": dataset.actions.shape[1], "sequence_length": args.sequence_length,
              "embed_dim": PRESETS[args.preset], "layers": 4, "heads": 4, "dropout": args.dropout,
              "rtg_scale": TASKS[dataset.task]["rtg_scale"],
              "heldout_episodes": heldout.tolist()}  # fmt: skip
    model = TransformerWorldModel(config).to(device)
    states, rewards = windows.states[windows.real], windows.rewards[windows.real]
    model.state_mean.copy_(torch.as_tensor(states.mean(0)))
    model.state_std.copy_(torch.as_tensor(states.std(0) + 1e-3))
    model.reward_mean.fill_(float(rewards.mean()))
    model.reward_std.fill_(float(rewards.std()) + 1e-3)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.model_learning_rate,
                                  weight_decay=args.weight_decay)  # fmt: skip
    schedule = torch.optim.lr_scheduler.LambdaLR(  # the linear warmup of the learning rate
        optimizer, lambda step: min((step + 1) / args.warmup_steps, 1.0))  # fmt: skip
    rng = np.random.default_rng(args.seed)
    names = ("rtg", "states", "actions", "rewards", "terminated")  # the step table, moved once
    steps = {name: torch.as_tensor(getattr(windows, name), device=device) for name in names}
    size = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"training the Transformer ({size:.2f}M parameters) on {len(train)} windows of "
          f"T = {args.sequence_length} ({len(heldout)} held-out episodes)")  # fmt: skip
    start, loss_sum, loss_count = time.time(), torch.zeros((), device=device), 0
    for iteration in range(1, args.model_iterations + 1):
        starts = rng.choice(train, args.model_batch_size)
        loss = world_model_loss(model, window_batch(steps, starts, args.sequence_length))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        optimizer.step()
        schedule.step()
        loss_sum, loss_count = loss_sum + loss.detach(), loss_count + 1
        if iteration % args.log_every == 0 or iteration == args.model_iterations:
            mean_loss = loss_sum.item() / loss_count
            nan = f"Transformer loss is {mean_loss} at iteration {iteration}"
            require(math.isfinite(mean_loss), f"{nan}; lower --model-learning-rate")
            speed = iteration / (time.time() - start)
            eta = (args.model_iterations - iteration) / speed / 60
            print(f"Transformer iteration {iteration}/{args.model_iterations} | {speed:.1f} it/s | "
                  f"loss {mean_loss:.3f} | eta {eta:.0f} min")  # fmt: skip
            loss_sum, loss_count = torch.zeros((), device=device), 0
    return model.eval().requires_grad_(False)


def load_world_model(path: Path, dataset: Dataset, device: torch.device) -> TransformerWorldModel:
    """A Transformer written by this script; one of other data or other sizes is refused."""
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
    except Exception as error:  # noqa: BLE001 - a corrupt file can fail in any unpickling step
        sys.exit(f"error: {path} is not a Transformer checkpoint ({type(error).__name__}); delete "
                 "it to retrain")  # fmt: skip
    ours = "embed_dim" in config
    require(ours, f"{path} is another model's checkpoint, not a Transformer; delete it to retrain")
    trained_on, name = config["dataset"], dataset.name
    require(trained_on == name, f"{path} was trained on {trained_on!r}, not {name!r}; retrain it")
    dims = (config["obs_dim"], config["act_dim"])
    data_dims = (dataset.observations.shape[1], dataset.actions.shape[1])
    require(dims == data_dims, f"{path} has (obs, act) sizes {dims}, the data {data_dims}")
    model = TransformerWorldModel(config).to(device)
    model.load_state_dict(checkpoint["model"])
    return model.eval().requires_grad_(False)


def mlp(in_dim: int, out_dim: int, hidden: int = 256) -> nn.Sequential:
    """A multilayer perceptron: two hidden layers of 256 ReLU units, three linear layers in all
    (the original TD3+BC and IQL networks, App. D)."""
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class DeterministicActor(nn.Module):
    """TD3+BC's tanh policy on normalized observations."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.net = mlp(obs_dim, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class TanhNormalActor(DeterministicActor):  # forward: tanh of the mean, evaluation's action
    """IQL's Tanh-Normal policy a = tanh(u), u ~ N(mu(s), exp(log_std)^2), a state-free std."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__(obs_dim, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) of dataset actions, with the tanh change of variables. Actions are first
        pulled inside |a| <= 0.999: soft actor-critic policies' data lies on the bound (atanh is
        infinite), and at 1 - 1e-6 (atanh 7.25) a few actions would dominate the actor's loss."""
        std = self.log_std.clamp(-5, 2).exp()  # unvalidated: a check is a GPU sync per call
        normal = torch.distributions.Normal(self.net(obs), std, validate_args=False)
        pi = TransformedDistribution(normal, TanhTransform(cache_size=1), validate_args=False)
        return pi.log_prob(action.clamp(-0.999, 0.999)).sum(-1)


class Critic(nn.Module):
    """Twin Q networks (TD3's clipped double Q-learning)."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def diffusion_mve_target(rewards, continues, bootstrap, gamma: float) -> torch.Tensor:
    """H-step Diffusion-MVE target y = sum_h gamma^h r_{t+h} + gamma^H Q(s_{t+H}) (Def. 4.1,
    Alg. 2). rewards and continues are (batch, H), continues[:, h] = 0 when step t+h ends the
    episode in a true terminal: past it nothing more is added, neither reward nor bootstrap.
    bootstrap (batch,) is the value at s_{t+H}."""
    target = bootstrap
    for h in reversed(range(rewards.shape[1])):  # y_h = r_h + gamma * c_h * y_{h+1}
        target = rewards[:, h] + gamma * continues[:, h] * target
    return target


def lambda_return(rewards, continues, values, gamma: float, lam: float) -> torch.Tensor:
    """Diffusion-MVE's lambda-return, T-IQL's target as it is DWM-IQL's (paper App. E, Eq. E.2;
    docs/decisions.md, "The lambda-return"). rewards, continues: (batch, H); values: (batch, H),
    values[:, h] = V(s_hat_{t+h+1}). From Q_{t+H} = V(s_hat_{t+H}) back to h = 0:
    Q_{t+h} = r_{t+h} + gamma c_{t+h} ((1 - lam) V(s_hat_{t+h+1}) + lam Q_{t+h+1})."""
    target = values[:, -1]
    for h in reversed(range(rewards.shape[1])):
        target = rewards[:, h] + gamma * continues[:, h] * ((1 - lam) * values[:, h] + lam * target)
    return target


def penalized_rewards(rewards, next_states, terminals, kappa: float) -> torch.Tensor:
    """r~_h = mean_i r^i_h - kappa max_{i,j} (|r^i_h - r^j_h|^2 + ||s^i_{h+1} - s^j_{h+1}||^2)
    (paper Eq. C.8). rewards (batch, m, H), next_states (batch, m, H, obs_dim) and terminals
    (batch, m, H) of m futures, the states in the learner's normalized units; returns (batch, H).
    The mean and the max at step h run over the futures still running there (not terminated
    before h), as for DWM-PQL (docs/decisions.md, "PQL")."""
    running = F.pad(~terminals[:, :, :-1], (1, 0), value=True).float()  # (batch, m, H)
    mean = (rewards * running).sum(1) / running.sum(1).clamp(min=1)
    reward_gaps = (rewards[:, :, None] - rewards[:, None]).pow(2)  # (batch, m, m, H)
    state_gaps = (next_states[:, :, None] - next_states[:, None]).pow(2).sum(-1)  # (batch, m, m, H)
    both_running = running[:, :, None] * running[:, None]  # (batch, m, m, H)
    return mean - kappa * ((reward_gaps + state_gaps) * both_running).amax(dim=(1, 2))


def imagined_rollout(model, batch: Transitions, rtg: float, args: Args, normalize, reward_scale):
    """Transformer futures of the dataset's (s_t, a_t): rewards r_t..r_{t+H-1} (scaled as the
    learner sees them, penalized for T-PQL), continues and s_hat_{t+1..t+H} (normalized), of shapes
    (batch, H), (batch, H), (batch, H, obs_dim). T-PQL samples m futures per pair and keeps the
    first one's states and terminals (as Alg. C.3 writes); once a future has terminated its
    continues are 0: the target never bootstraps through it."""
    pql = args.algo == "pql"
    size, m = len(batch.actions), args.num_samples if pql else 1
    g_eval = torch.full((size * m,), rtg, device=batch.actions.device)
    states, actions = (column.repeat_interleave(m, 0) for column in batch[:2])  # m copies of each
    futures = sample_futures(model, states, actions, g_eval, args.horizon)
    states = normalize(futures.states[:, 1:]).reshape(size, m, args.horizon, -1)  # (b, m, H, obs)
    rewards = (futures.rewards * reward_scale).reshape(size, m, -1)
    terminals = futures.terminals.reshape(size, m, -1)
    rewards = penalized_rewards(rewards, states, terminals, args.kappa) if pql else rewards[:, 0]
    return rewards, 1.0 - terminals[:, 0].float(), states[:, 0]


def expectile_loss(difference: torch.Tensor, expectile: float) -> torch.Tensor:
    """L(u) = |expectile - 1(u < 0)| u^2, the paper's L^tau (Eq. C.4)."""
    return (torch.abs(expectile - (difference < 0).float()) * difference.pow(2)).mean()


def iql_reward_scale(dataset: Dataset) -> float:
    """IQL's reward scale, 1000 / (max - min episode return) (Kostrikov et al.'s for locomotion),
    applied here to every task, the mazes too (docs/decisions.md, "The mazes")."""
    returns = [segment.sum() for segment in np.split(dataset.rewards, dataset.episode_ends[:-1])]
    return 1000.0 / max(max(returns) - min(returns), 1e-6)


def soft_update(net: nn.Module, target_net: nn.Module, tau: float) -> None:
    with torch.no_grad():  # one fused call for every parameter (torch's foreach kernels)
        torch._foreach_lerp_([*target_net.parameters()], [*net.parameters()], tau)


def main(args: Args) -> None:
    """T-MVE: the Transformer world model (trained or loaded), then the learner's loop."""
    check_args(args, ARG_INTERVALS)
    device = resolve_device(args.device)
    for seed_rng in (random.seed, np.random.seed, torch.manual_seed):
        seed_rng(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    require(dataset.eval_env != "", NO_ANTMAZE_ENV)  # before training: the runs evaluate
    obs_dim, act_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    columns = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations)
    continues = 1.0 - torch.as_tensor(dataset.terminals, device=device).float()
    data = Transitions(*(torch.as_tensor(column, device=device) for column in columns), continues)

    # The Transformer: loaded from disk when it exists, else trained once per dataset and saved.
    default_path = Path(args.output_dir) / "transformer" / f"{dataset.name}.pt"
    model_path = Path(args.model_checkpoint or default_path)
    folder = model_path.is_dir()
    require(not folder, f"--model-checkpoint {model_path} is a folder; name the .pt file")
    modelled = model_path.exists() or not args.resume  # a run to resume made its model first
    require(modelled, f"--resume but no run here: no model at {model_path}; start anew")
    world_model = load_world_model(model_path, dataset, device) if model_path.exists() else None
    T = world_model.horizon if world_model else args.sequence_length
    short = not args.model_only and args.horizon >= T  # checked before any training
    require(not short, f"--horizon {args.horizon} must be in [1, T) with the Transformer's T = {T}")
    aimless = args.rtg is None and not args.model_only and "reset_cell" in dataset.evaluation
    require(not aimless, "antmaze scores success, not a return: give the Transformer's --rtg")
    # Decision Transformer's undiscounted return-to-go (gamma = 1): the paper conditions the
    # Transformer on DT's target returns, over the same RTG scale as the DWM's.
    windows = build_windows(dataset, T, gamma=1.0)
    if world_model:
        print(f"loaded the Transformer {model_path}")
    else:
        heldout = heldout_episodes(len(dataset.episode_ends), args.holdout_fraction)
        train_starts = windows.starts[~np.isin(windows.episodes, heldout)]
        split = f"{len(heldout)} of {len(dataset.episode_ends)} episodes held out"
        require(len(train_starts) > 0, f"{dataset.name} has no window of {T} steps to train on "
                f"({split}, and one cut by a timeout must be at least T long); lower "
                "--sequence-length or --holdout-fraction")  # fmt: skip
        world_model = train_world_model(dataset, windows, train_starts, heldout, args, device)
        checkpoint = {"config": world_model.config, "model": world_model.state_dict()}
        save_atomically(checkpoint, model_path)
        print(f"wrote {model_path}")
    if args.model_only:
        sys.exit(0)

    spec = dataset.evaluation
    default_rtg = DEFAULT_RTG.get(dataset.task, spec["expert"]) / spec["rtg_scale"]
    rtg = args.rtg if args.rtg is not None else default_rtg
    obs_mean, obs_std = data.observations.mean(0), data.observations.std(0) + 1e-3
    # reward normalization for IQL and PQL (paper App. D), none for TD3+BC
    reward_scale = 1.0 if args.algo == "td3bc" else iql_reward_scale(dataset)
    bound = args.target_bound == "data"
    watch = TargetWatch(data.rewards * reward_scale, dataset.episode_ends, args.gamma, bound)

    def normalize(obs: torch.Tensor) -> torch.Tensor:
        return (obs - obs_mean) / obs_std

    def rollout(batch: Transitions) -> tuple[torch.Tensor, ...]:  # as the learner sees them
        return imagined_rollout(world_model, batch, rtg, args, normalize, reward_scale)

    def update(optimizer: torch.optim.Adam, loss: torch.Tensor) -> torch.Tensor:  # one Adam step
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss  # for the log

    critic = Critic(obs_dim, act_dim).to(device)
    critic_target = copy.deepcopy(critic)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate)
    if args.algo == "td3bc":
        actor = DeterministicActor(obs_dim, act_dim).to(device)
        actor_target = copy.deepcopy(actor)
    else:
        actor, value = TanhNormalActor(obs_dim, act_dim).to(device), mlp(obs_dim, 1).to(device)
        value_optimizer = torch.optim.Adam(value.parameters(), lr=args.learning_rate)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)

    algorithm = {"td3bc": "T-TD3BC", "iql": "T-IQL", "pql": "T-PQL"}[args.algo]
    print(f"{algorithm} on {dataset.name} ({len(data.rewards)} transitions), Transformer "
          f"{model_path}, H = {args.horizon}, g_eval = {rtg:.2f}, device {device}")  # fmt: skip
    parts = {"actor": actor, "critic": critic, "critic_target": critic_target, "watch": watch,
             "actor_optimizer": actor_optimizer, "critic_optimizer": critic_optimizer}  # fmt: skip
    parts |= {"actor_target": actor_target} if args.algo == "td3bc" else {"value": value,
              "value_optimizer": value_optimizer}  # fmt: skip
    run_dir, state = start_run(args, f"{dataset.name}__{args.exp_name}__{args.seed}", parts, device)
    start_time, cache, cache_report = time.time(), None, None
    if args.futures_per_pair > 0:  # the Transformer's targets, keyed by all that decides them
        key = {"algo": args.algo, "rtg": rtg, "horizon": args.horizon, "kappa": args.kappa,
               "num_samples": args.num_samples, "reward_scale": float(reward_scale)}  # fmt: skip
        cache, cache_report = rollout_cache(rollout, data, model_path, key, args)
    if args.track:  # wandb mirrors the tensorboard scalars (CleanRL)
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=state["iterations_done"] + 1)  # no step twice
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    evaluations, train_time, tick = state["evaluations"], state["train_time"], time.time()
    start_time -= state["wall_time_s"]  # a resumed run's clocks go on
    actor_loss, value_loss = torch.zeros((), device=device), torch.zeros((), device=device)
    # One iteration: a batch of dataset pairs (s_t, a_t); H steps from each by the Transformer, one
    # token step at a time given g_eval (a return-to-go over the task's RTG scale: hopper's 9.0 is
    # DT's 3600), or read from the rollout cache; --algo's target (Diffusion-MVE's; its
    # lambda-return for IQL; penalized for PQL), clipped to the returns the data allows (the bound,
    # not in the paper: docs/decisions.md, "Bounded TD targets"); then --algo's updates.
    for iteration in range(state["iterations_done"] + 1, args.num_iterations + 1):
        # ALGO LOGIC (paper Alg. 2, the Transformer's futures): "Sample (s_t, a_t) from D_offline"
        index = torch.randint(len(data.rewards), (args.batch_size,), device=device)
        batch = Transitions(*(column[index] for column in data))
        obs = normalize(batch.observations)

        with torch.no_grad():
            # "Sample r_t, s_{t+1}, ..., s_{t+H}" from the Transformer, step by step (T-PQL: m)
            if cache:  # one of the M cached futures of each pair
                choice = torch.randint(args.futures_per_pair, (args.batch_size,), device=device)
                rewards, continues, future_obs = (x[index, choice] for x in cache)
            else:
                rewards, continues, future_obs = rollout(batch)
            last_obs = future_obs[:, -1]
            # the DWM methods' targets: H-step Diffusion-MVE (TD3+BC, PQL), lambda-return (IQL)
            if args.algo == "td3bc":  # target policy smoothing (TD3)
                noise = torch.randn_like(batch.actions) * args.policy_noise
                noise = noise.clamp(-args.noise_clip, args.noise_clip)
                last_action = (actor_target(last_obs) + noise).clamp(-1, 1)
                bootstrap = torch.min(*critic_target(last_obs, last_action))
                target = diffusion_mve_target(rewards, continues, bootstrap, args.gamma)
            elif args.algo == "iql":
                future_values = value(future_obs).squeeze(-1)  # (batch, H): V(s_hat_{t+1..t+H})
                bootstrap = future_values[:, -1]
                target = lambda_return(rewards, continues, future_values, args.gamma, args.lam)
            else:
                bootstrap = value(last_obs).squeeze(-1)
                target = diffusion_mve_target(rewards, continues, bootstrap, args.gamma)
            target = watch(target)
            if args.algo != "td3bc":
                target_q = torch.min(*critic_target(obs, batch.actions))

        if args.algo != "td3bc":  # V: expectile regression (IQL) or MSE (PQL) on min_i Q_bar_i
            v = value(obs).squeeze(-1)
            if args.algo == "iql":
                value_loss = update(value_optimizer, expectile_loss(target_q - v, args.expectile))
            else:
                value_loss = update(value_optimizer, F.mse_loss(v, target_q))

        # "update the critic": both Q_phi_i regress to y
        q1, q2 = critic(obs, batch.actions)
        critic_loss = update(critic_optimizer, F.mse_loss(q1, target) + F.mse_loss(q2, target))

        if args.algo == "td3bc" and iteration % args.policy_frequency == 0:  # delayed, as TD3+BC
            policy_action = actor(obs)
            q = critic(obs, policy_action)[0]
            bc_weight = args.alpha / q.abs().mean().detach()
            actor_loss = -bc_weight * q.mean() + F.mse_loss(policy_action, batch.actions)
            update(actor_optimizer, actor_loss)
            soft_update(actor, actor_target, args.tau)
            soft_update(critic, critic_target, args.tau)
        elif args.algo != "td3bc":  # IQL's advantage-weighted regression, targets every iteration
            with torch.no_grad():
                weights = torch.exp(args.beta * (torch.min(q1, q2) - v)).clamp(max=args.max_weight)
            actor_loss = -(weights * actor.log_prob(obs, batch.actions)).mean()
            update(actor_optimizer, actor_loss)
            soft_update(critic, critic_target, args.tau)

        if iteration % args.log_every == 0:
            speed = iteration / (train_time + time.time() - tick)
            mean_target, outside = watch.check(iteration)  # the raw targets since the last check
            scalars = {"losses/critic": critic_loss.item(), "losses/actor": actor_loss.item(),
                       "losses/value": value_loss.item(),
                       "values/bootstrap": bootstrap.mean().item(),
                       "values/q_data": q1.mean().item(), "values/mean_raw_target": mean_target,
                       "values/target_outside_fraction": outside, "charts/alarm": watch.level(),
                       "charts/iterations_per_second": speed}  # fmt: skip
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
            returns = evaluate(actor, spec, args.eval_episodes, args.seed, obs_mean, obs_std)
            scores = np.array([normalized_score(spec, r) for r in returns])
            mean_target, outside = watch.check(iteration)
            evaluations.append({
                "iteration": iteration, "return_mean": float(returns.mean()),
                "return_std": float(returns.std()), "normalized_mean": float(scores.mean()),
                "normalized_std": float(scores.std()),
                "mean_raw_target": mean_target, "target_outside_fraction": outside,
            })  # fmt: skip
            writer.add_scalar("charts/return", returns.mean(), iteration)
            writer.add_scalar("charts/normalized_score", scores.mean(), iteration)
            print(f"evaluation at {iteration}: return {returns.mean():.1f} +- {returns.std():.1f}, "
                  f"normalized score {scores.mean():.1f} (D4RL 0-100)")  # fmt: skip
            # The policy and results.json after every evaluation: an interrupted run keeps them.
            policy = {"actor": actor.state_dict(), "act_dim": act_dim, "obs_mean": obs_mean,
                      "obs_std": obs_std, "evaluation": spec}  # fmt: skip
            save_atomically(policy, run_dir / "policy.pt")
            results = {"algorithm": algorithm, "dataset": dataset.name, "evaluation": spec,
                       "config": vars(args) | {"rtg": rtg}, "model_checkpoint": str(model_path),
                       "dwm_checkpoint": None, "iterations_done": iteration,
                       "evaluations": evaluations, "iterations_per_second": iteration / train_time,
                       "rollout_cache": cache_report, "wall_time_s": time.time() - start_time,
                       "cpu_time_s": state["cpu_time_s"] + time.process_time(),  # all sittings' CPU
                       **watch.report()}  # fmt: skip
            save_atomically(results, run_dir / "results.json")
            save_training_state(run_dir, args, parts, results | {"train_time": train_time})
            tick = time.time()

    writer.close()
    final_score = evaluations[-1]["normalized_mean"]
    print(f"final normalized score {final_score:.1f}; wrote {run_dir / 'results.json'}")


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
# --- copied block: dwm-windows (keep identical in every script) ---
class Windows(NamedTuple):
    """Length-T training windows of a dataset, as rows of a padded step table."""

    starts: np.ndarray  # (num_windows,) first row of each window in the tables below
    episodes: np.ndarray  # (num_windows,) episode index of each window
    inside: np.ndarray  # (num_windows,) bool: all T steps are real (no padding after a terminal)
    real: np.ndarray  # (rows,) bool: the row is a step of the data, not absorbing padding
    states: np.ndarray  # (rows, obs_dim)
    actions: np.ndarray  # (rows, act_dim)
    rewards: np.ndarray  # (rows,)
    terminated: np.ndarray  # (rows,) bool
    rtg: np.ndarray  # (rows,) discounted return-to-go to the episode's end, over the RTG scale


def build_windows(dataset: Dataset, horizon: int, gamma: float) -> Windows:
    """Cut every episode into length-T windows (paper Alg. 1, line 3) with the RTG to its end.

    Episodes that end in a true terminal are padded with T - 1 absorbing steps (the terminal state,
    zero reward, terminated) so that windows starting in the last T - 1 steps exist and teach the
    DWM that a terminal ends the future. Episodes cut by a timeout are not padded: their future is
    unknown, so only windows that fit inside them are used.
    """
    rtg_scale, act_dim = TASKS[dataset.task]["rtg_scale"], dataset.actions.shape[1]
    starts, episodes, inside, tables, row, begin = [], [], [], [], 0, 0
    for episode, end in enumerate(dataset.episode_ends):
        length, terminal = end - begin, bool(dataset.terminals[end - 1])
        pad = horizon - 1 if terminal else 0
        last_state = np.repeat(dataset.next_observations[end - 1 : end], pad, 0)
        states = np.concatenate([dataset.observations[begin:end], last_state])
        rewards = np.concatenate([dataset.rewards[begin:end], np.zeros(pad, np.float32)])
        terminated = np.concatenate([dataset.terminals[begin:end], np.ones(pad, bool)])
        actions = np.concatenate([dataset.actions[begin:end], np.zeros((pad, act_dim), np.float32)])
        rtg, running = np.zeros(length + pad, np.float64), 0.0
        for t in reversed(range(length)):  # g_t = r_t + gamma * g_{t+1}
            running = dataset.rewards[begin + t] + gamma * running
            rtg[t] = running
        count = length if terminal else max(length - horizon + 1, 0)
        starts.append(row + np.arange(count))
        episodes.append(np.full(count, episode))
        inside.append(np.arange(count) + horizon <= length)
        real = np.arange(length + pad) < length
        tables.append((real, states, actions, rewards, terminated, rtg / rtg_scale))
        row, begin = row + length + pad, end
    *columns, rtg = (np.concatenate(column) for column in zip(*tables))
    index = (np.concatenate(starts), np.concatenate(episodes), np.concatenate(inside))
    return Windows(*index, *columns, rtg.astype(np.float32))


def heldout_episodes(num_episodes: int, fraction: float) -> np.ndarray:
    """Episodes kept out of training, fixed by the data (not --seed): all models share them."""
    count = round(fraction * num_episodes) if num_episodes > 1 else 0
    return np.sort(np.random.default_rng(0).permutation(num_episodes)[:count])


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
