"""DA-TD3BC / DA-IQL: TD3+BC or IQL on the data plus a transition diffusion model's samples.

The paper's data augmentation (DA) baseline (App. "Additional Baselines: Data Augmentation", after
SynthER, Lu et al. 2023): an unconditional diffusion model learns the data's single transitions
(s, a, r, s', d), trained as the Diffusion World Model (DWM) is (its preprocessing, K = 5, N = 3
steps); its samples join the real transitions, and plain TD3+BC (twin delayed deep deterministic
policy gradient (TD3) plus behavior cloning (BC)) or implicit Q-learning (IQL) trains on the union
as dwm_td3bc.py and dwm_iql.py do on the real data alone: the comparison differs only in the data.

    python data_augmentation.py --env hopper-medium-v2 --algo td3bc
    python data_augmentation.py --env hopper-medium-v2 --model-only    # only the transition model

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; `TransitionDiffusion`, its loss and sampler, the
learners' networks (`# ALGO LOGIC`); `main`, whose loop is TD3+BC's and IQL's; then the copied
blocks: data, utilities, the target watch (a bound on each temporal-difference (TD) target, an
alarm), evaluation, resume."""

from __future__ import annotations

import contextlib
import copy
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
    exp_name: str = "da"
    """name of this experiment (the run directory's name adds the algorithm: da_td3bc, da_iql)"""
    seed: int = 1
    """seed of the experiment"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where to train: `auto` takes CUDA when it is available"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "dwm"
    """the wandb project name"""
    output_dir: str = "runs"
    """root folder of run directories; transition models go to {output-dir}/da"""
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
    # --- the transition diffusion model (paper App. "Data Augmentation"; as the DWM, App. A) ---
    model_checkpoint: str | None = None
    """transition model, trained here when missing (None: {output-dir}/da/{dataset}.pt)"""
    preset: Literal["paper", "small"] = "paper"
    """`paper`: SynthER's denoiser size, noise prediction, CDF states; `small`: as train_dwm.py's"""
    diffusion_steps: int = 5
    """K, diffusion steps of training (the paper's value, as the DWM's)"""
    model_iterations: int = 2_000_000
    """training iterations (the DWM's: paper App. A)"""
    model_batch_size: int = 64
    """transitions per training batch (the DWM's batch size)"""
    model_learning_rate: float = 1e-4
    """Adam learning rate (the DWM's)"""
    model_only: bool = False
    """train (or find) the transition model and stop (benchmarks/sweep.py's first stage)"""
    synthetic_size: int | None = None
    """synthetic transitions to add (None: as many as the data has, half of each batch; 0: none)"""
    sampling_steps: int = 3
    """N, stride-sampling steps (the paper's value; SynthER uses 128)"""
    temperature: float = 0.5
    """noise temperature alpha of sampling (the DWM's, the paper's value)"""
    sample_batch_size: int = 100_000
    """transitions per model call while sampling (SynthER's)"""
    # --- TD3+BC and IQL (paper App. D, Table D.1), as dwm_td3bc.py and dwm_iql.py run them ---
    algo: Literal["td3bc", "iql"] = "td3bc"
    """DA-TD3BC or DA-IQL"""
    num_iterations: int = 1_000_000
    """reinforcement learning (RL) iterations (paper: 1e6 for model-free methods)"""
    batch_size: int = 128
    """transitions per iteration (the paper's value)"""
    gamma: float = 0.99
    """discount (the paper's value)"""
    learning_rate: float = 3e-4
    """Adam learning rate of every network (the paper's value)"""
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
    """IQL: expectile of the value loss (the paper's tau)"""
    beta: float = 3.0
    """IQL: inverse temperature of the advantage weights (the paper's value)"""
    max_weight: float = 100.0
    """IQL: clip of the advantage weights (the paper's value)"""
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
    "diffusion_steps": "[1, inf)", "model_iterations": "[1, inf)", "model_batch_size": "[1, inf)",
    "model_learning_rate": "(0, inf)", "synthetic_size": "[0, inf)", "sampling_steps": "[1, inf)",
    "temperature": "[0, inf)", "sample_batch_size": "[1, inf)", "num_iterations": "[1, inf)",
    "batch_size": "[1, inf)", "gamma": "[0, 1)", "learning_rate": "(0, inf)", "tau": "(0, 1]",
    "policy_noise": "[0, inf)", "noise_clip": "[0, inf)", "policy_frequency": "[1, inf)",
    "alpha": "[0, inf)", "expectile": "(0, 1)", "beta": "[0, inf)", "max_weight": "(0, inf)",
    "eval_every": "[1, inf)", "eval_episodes": "[1, inf)", "log_every": "[1, inf)",
}  # fmt: skip


# ALGO LOGIC: the transition diffusion model (SynthER-type, trained as the DWM), then the learners;
# the copied blocks after `main` are the infrastructure.

# Per preset: the denoiser's width and residual blocks, what it predicts, how states are normalized.
# `paper`: SynthER's size, the DWM's noise prediction (paper Eq. 1) and states by their marginal
# cumulative distribution function (CDF), the DA preprocessing; `small`: about train_dwm.py's small
# preset (1M parameters), its x0 prediction and standardized states, which learn on a CPU.
PRESETS = {"paper": (2048, 6, "epsilon", "cdf"), "small": (512, 3, "x0", "gaussian")}
EMBED_DIM = 128  # the diffusion step's sinusoidal embedding


class Transitions(NamedTuple):  # transitions on the device, real or synthetic
    observations: torch.Tensor  # (N, obs_dim), dataset units
    actions: torch.Tensor  # (N, act_dim)
    rewards: torch.Tensor  # (N,)
    next_observations: torch.Tensor  # (N, obs_dim)
    continues: torch.Tensor  # (N,) 0 where the transition ends in a true terminal, else 1


def cosine_schedule(diffusion_steps: int, s: float = 0.008) -> torch.Tensor:
    """alpha_bar_k, k = 0..K, of the cosine schedule (Nichol & Dhariwal 2021, eq. 17), the DWM's."""
    k = torch.arange(diffusion_steps + 1, dtype=torch.float64)
    f = torch.cos((k / diffusion_steps + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)])


class TransitionDiffusion(nn.Module):
    """An unconditional diffusion model of single transitions x = [s, a, r, s', d] (SynthER-type).

    In the model's space (the DWM's preprocessing, as the paper's DA runs): states by their marginal
    CDF to [-1, 1] (or standardized), rewards min-max to [-1, 1], d = 1 at a true terminal, else -1
    (SynthER models the terminal too). The denoiser: SynthER's residual multilayer perceptron (MLP)
    on x_k and an embedding of k; its output reads as the noise or x0 (config["prediction"]).
    """

    def __init__(self, config: dict):
        super().__init__()
        self.config, obs_dim, width = config, config["obs_dim"], config["width"]
        self.dim = dim = 2 * obs_dim + config["act_dim"] + 2
        self.embed = nn.Sequential(nn.Linear(EMBED_DIM, width), nn.Mish(), nn.Linear(width, width))
        self.input = nn.Linear(dim, width)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(width), nn.Mish(), nn.Linear(width, width))
            for _ in range(config["blocks"])
        )
        self.output = nn.Sequential(nn.LayerNorm(width), nn.Mish(), nn.Linear(width, dim))
        self.register_buffer("alpha_bar", cosine_schedule(config["diffusion_steps"]).float())
        self.register_buffer("state_quantiles", torch.zeros(obs_dim, config["num_quantiles"]))
        self.register_buffer("state_mean", torch.zeros(obs_dim))
        self.register_buffer("state_std", torch.ones(obs_dim))
        self.register_buffer("reward_range", torch.zeros(2))
        # The training rows' range in the model's space, per entry: x0 estimates are clipped.
        self.register_buffer("x0_low", -torch.ones(dim))
        self.register_buffer("x0_high", torch.ones(dim))

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        half = EMBED_DIM // 2
        frequencies = torch.exp(-math.log(10000) * torch.arange(half, device=k.device) / (half - 1))
        angles = k.float()[:, None] * frequencies
        h = self.input(x_k) + self.embed(torch.cat([angles.sin(), angles.cos()], -1))
        for block in self.blocks:
            h = h + block(h)
        return self.output(h)

    def states(self, states: np.ndarray, inverse: bool = False) -> np.ndarray:
        """States to the model's space (or back): by the marginal CDF (the DWM's) or z-scores."""
        if self.config["state_normalizer"] == "gaussian":
            mean, std = self.state_mean.cpu().numpy(), self.state_std.cpu().numpy()
            return states * std + mean if inverse else (states - mean) / std
        levels = np.linspace(-1, 1, self.config["num_quantiles"])
        maps = [(levels, q) if inverse else (q, levels) for q in self.state_quantiles.cpu().numpy()]
        return np.stack([np.interp(states[:, i], *xp_fp) for i, xp_fp in enumerate(maps)], 1)

    def encode(self, dataset: Dataset) -> np.ndarray:
        """The data's transitions as rows of the model's space, (N, dim)."""
        low, high = self.reward_range.tolist()
        rewards = 2 * (dataset.rewards - low) / max(high - low, 1e-6) - 1
        flags = dataset.terminals.astype(np.float32) * 2 - 1
        columns = (self.states(dataset.observations), dataset.actions, rewards[:, None],
                   self.states(dataset.next_observations), flags[:, None])  # fmt: skip
        return np.concatenate(columns, 1).astype(np.float32)

    def decode(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """Rows of the model's space back to (s, a, r, s', terminal) in dataset units."""
        obs_dim, act_dim = self.config["obs_dim"], self.config["act_dim"]
        low, high = self.reward_range.tolist()
        states, actions = self.states(x[:, :obs_dim], True), x[:, obs_dim : obs_dim + act_dim]
        rewards = (x[:, obs_dim + act_dim] + 1) / 2 * (high - low) + low
        next_states = self.states(x[:, obs_dim + act_dim + 1 : -1], True)
        return states, actions, rewards, next_states, x[:, -1] > 0


def fit_normalizers(model: TransitionDiffusion, dataset: Dataset) -> np.ndarray:
    """Quantiles, mean and std of the data's states and its reward range; then the rows' range."""
    states = np.concatenate([dataset.observations, dataset.next_observations])
    levels = np.linspace(0, 1, model.config["num_quantiles"])
    model.state_quantiles.copy_(torch.as_tensor(np.quantile(states, levels, axis=0).T))
    model.state_mean.copy_(torch.as_tensor(states.mean(0)))
    model.state_std.copy_(torch.as_tensor(states.std(0) + 1e-3))
    model.reward_range.copy_(torch.tensor([dataset.rewards.min(), dataset.rewards.max()]))
    rows = model.encode(dataset)
    model.x0_low.copy_(torch.as_tensor(rows.min(0)))
    model.x0_high.copy_(torch.as_tensor(rows.max(0)))
    return rows


def diffusion_loss(model: TransitionDiffusion, x0: torch.Tensor) -> torch.Tensor:
    """The DWM's denoising loss without a condition (paper Eq. 1; the noise or x0 as target)."""
    k = torch.randint(1, len(model.alpha_bar), (len(x0),), device=x0.device)  # k uniform in 1..K
    alpha_bar, noise = model.alpha_bar[k][:, None], torch.randn_like(x0)
    output = model(alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise, k)
    return ((output - (noise if model.config["prediction"] == "epsilon" else x0)) ** 2).mean()


@torch.no_grad()
def sample_rows(model: TransitionDiffusion, count: int, sampling_steps: int, temperature: float):
    """`count` rows of the model's space by the DWM's stride sampler (paper App. A, Eq. A.2): N of
    the K steps, the posterior q(x_{k'} | x_k, x0) over each stride, noise scaled by alpha."""
    device, diffusion_steps = model.alpha_bar.device, len(model.alpha_bar) - 1
    x = torch.randn(count, model.dim, device=device)  # x_K ~ N(0, I)
    steps = torch.linspace(diffusion_steps, 1, sampling_steps).round().long().tolist()  # K, ..., 1
    for k, k_previous in zip(steps, steps[1:] + [0]):
        alpha_bar, alpha_bar_prev = model.alpha_bar[k], model.alpha_bar[k_previous]
        output = model(x, torch.full((count,), k, device=device))
        if model.config["prediction"] == "epsilon":
            output = (x - (1 - alpha_bar).sqrt() * output) / alpha_bar.sqrt()
        x0 = output.clamp(model.x0_low, model.x0_high)  # Decision Diffuser's clip_denoised
        beta = 1 - alpha_bar / alpha_bar_prev
        mean = alpha_bar_prev.sqrt() * beta * x0 + (1 - beta).sqrt() * (1 - alpha_bar_prev) * x
        std = (beta * (1 - alpha_bar_prev) / (1 - alpha_bar)).sqrt()
        x = mean / (1 - alpha_bar) + temperature * std * torch.randn_like(x)
    return x


def train_transition_model(dataset: Dataset, args: Args, device) -> TransitionDiffusion:
    """Denoising on the data's transitions with Adam, an EMA of the weights (the DWM's: App. A)."""
    width, blocks, prediction, state_normalizer = PRESETS[args.preset]
    config = {"dataset": dataset.name, "obs_dim": dataset.observations.shape[1],
              "act_dim": dataset.actions.shape[1], "width": width, "blocks": blocks,
              "prediction": prediction, "state_normalizer": state_normalizer, "num_quantiles": 1001,
              "diffusion_steps": args.diffusion_steps}  # fmt: skip
    model = TransitionDiffusion(config).to(device)
    rows = torch.as_tensor(fit_normalizers(model, dataset), device=device)
    ema = copy.deepcopy(model).requires_grad_(False)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.model_learning_rate)
    size = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"transition model on {dataset.name}: {len(rows)} transitions, {size:.2f}M parameters "
          f"({args.preset} preset, predicts {prediction}, {state_normalizer} states)")  # fmt: skip
    start, loss_sum, loss_count = time.time(), torch.zeros((), device=device), 0
    for iteration in range(1, args.model_iterations + 1):
        index = torch.randint(len(rows), (args.model_batch_size,), device=device)
        loss = update(optimizer, diffusion_loss(model, rows[index]))
        loss_sum, loss_count = loss_sum + loss.detach(), loss_count + 1
        if iteration % 10 == 0:  # the DWM's EMA: every 10 iterations, decay 0.995 after 2,000
            decay = 0.0 if iteration < 2_000 else 0.995
            with torch.no_grad():  # else every update joins a graph that grows with the training
                torch._foreach_lerp_([*ema.parameters()], [*model.parameters()], 1 - decay)  # fused
        if iteration % args.log_every == 0 or iteration == args.model_iterations:
            mean_loss = loss_sum.item() / loss_count
            nan = f"diffusion loss is {mean_loss} at iteration {iteration}"
            require(math.isfinite(mean_loss), f"{nan}; lower --model-learning-rate")
            speed = iteration / (time.time() - start)
            print(f"model iteration {iteration}/{args.model_iterations} | {speed:.0f} it/s | "
                  f"loss {mean_loss:.4f}")  # fmt: skip
            loss_sum, loss_count = torch.zeros((), device=device), 0
    return ema.eval()


def load_transition_model(path: Path, dataset: Dataset, device) -> TransitionDiffusion:
    """A transition model written by this script; one of other data or other sizes is refused."""
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
        model = TransitionDiffusion(config).to(device)
    except Exception as error:  # noqa: BLE001 - a corrupt or foreign file fails in any step
        sys.exit(f"error: {path} is not a transition model of data_augmentation.py "
                 f"({type(error).__name__}); delete it to retrain")  # fmt: skip
    trained_on, name = config["dataset"], dataset.name
    require(trained_on == name, f"{path} was trained on {trained_on!r}, not {name!r}; retrain it")
    dims = (config["obs_dim"], config["act_dim"])
    data_dims = (dataset.observations.shape[1], dataset.actions.shape[1])
    require(dims == data_dims, f"{path} has (obs, act) sizes {dims}, the data {data_dims}")
    model.load_state_dict(checkpoint["model"])
    return model.eval().requires_grad_(False)


def synthesize(model: TransitionDiffusion, count: int, args: Args) -> Transitions:
    """`count` synthetic transitions in dataset units, sampled in batches (SynthER's generator)."""
    parts, start = [], time.time()
    for first in range(0, count, args.sample_batch_size):
        stop = min(first + args.sample_batch_size, count)
        x = sample_rows(model, stop - first, args.sampling_steps, args.temperature).cpu().numpy()
        parts.append(model.decode(x))
        print(f"\rsampling: {stop}/{count} transitions, {time.time() - start:.0f} s", end="")
    print()
    obs, actions, rewards, next_obs, terminals = (np.concatenate(p) for p in zip(*parts))
    columns = (obs, actions, rewards, next_obs, 1.0 - terminals)
    device = model.alpha_bar.device
    return Transitions(*(torch.as_tensor(c, dtype=torch.float32, device=device) for c in columns))


def seed_everything(seed: int) -> None:
    """Python's, numpy's and torch's generators from one seed (at the start, again before RL)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def update(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> torch.Tensor:  # one Adam step
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss  # for the log


def mlp(in_dim: int, out_dim: int, hidden: int = 256) -> nn.Sequential:
    """Two hidden layers of 256 ReLU units, a linear output (TD3+BC's and IQL's, paper App. D)."""
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class Actor(nn.Module):  # TD3+BC's tanh policy on normalized observations
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.net = mlp(obs_dim, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class TanhNormalActor(Actor):  # forward: tanh of the mean, evaluation's action
    """IQL's policy a = tanh(u), u ~ N(mu(s), exp(log_std)^2), a state-free std."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__(obs_dim, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) with the tanh change of variables; actions pulled inside |a| <= 0.999:
        soft actor-critic policies' data lies on the bound, where atanh is infinite."""
        std = self.log_std.clamp(-5, 2).exp()  # unvalidated: a check is a GPU sync per call
        normal = torch.distributions.Normal(self.net(obs), std, validate_args=False)
        pi = TransformedDistribution(normal, TanhTransform(cache_size=1), validate_args=False)
        return pi.log_prob(action.clamp(-0.999, 0.999)).sum(-1)


class Critic(nn.Module):  # twin Q networks
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def expectile_loss(difference: torch.Tensor, expectile: float) -> torch.Tensor:
    """L(u) = |expectile - 1(u < 0)| u^2, IQL's value loss (paper Eq. C.4)."""
    return (torch.abs(expectile - (difference < 0).float()) * difference.pow(2)).mean()


def iql_reward_scale(dataset: Dataset) -> float:
    """IQL's reward scale, 1000 / (max - min episode return) (Kostrikov et al.'s for locomotion),
    applied here to every task, the mazes too (docs/decisions.md, "The mazes")."""
    returns = [segment.sum() for segment in np.split(dataset.rewards, dataset.episode_ends[:-1])]
    return 1000.0 / max(max(returns) - min(returns), 1e-6)


def main(args: Args) -> None:
    """DA: the transition model (trained or loaded), its data, then the learner's loop."""
    check_args(args, ARG_INTERVALS)
    device = resolve_device(args.device)
    seed_everything(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    require(dataset.eval_env != "" or args.model_only, NO_ANTMAZE_ENV)  # before training
    obs_dim, act_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    columns = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations)
    continues = 1.0 - torch.as_tensor(dataset.terminals, device=device).float()
    data = Transitions(*(torch.as_tensor(column, device=device) for column in columns), continues)

    # The transition model: loaded from disk when it exists, else trained and saved; then its
    # samples (SynthER's generator). With --synthetic-size 0 neither: plain TD3+BC or IQL.
    synthetic_size = len(data.rewards) if args.synthetic_size is None else args.synthetic_size
    model_path = Path(args.model_checkpoint or Path(args.output_dir) / "da" / f"{dataset.name}.pt")
    require(not model_path.is_dir(), f"--model-checkpoint {model_path} is a folder; name the file")
    modelled = model_path.exists() or synthetic_size == 0 or not args.resume  # made before the run
    require(modelled, f"--resume but no run here: no model at {model_path}; start anew")
    k_ok = args.sampling_steps <= args.diffusion_steps or model_path.exists()
    require(k_ok, f"--sampling-steps {args.sampling_steps} must be at most --diffusion-steps")
    start_time, model = time.time(), None
    if model_path.exists() and (synthetic_size > 0 or args.model_only):
        model = load_transition_model(model_path, dataset, device)
        k = len(model.alpha_bar) - 1
        require(args.sampling_steps <= k, f"--sampling-steps must be at most the model's K = {k}")
        print(f"loaded the transition model {model_path}")
    elif synthetic_size > 0 or args.model_only:
        model = train_transition_model(dataset, args, device)
        save_atomically({"config": model.config, "model": model.state_dict()}, model_path)
        print(f"wrote {model_path}")
    if args.model_only:
        sys.exit(0)
    seed_everything(args.seed)  # the samples: of the model and the seed, trained now or loaded
    synthetic = synthesize(model, synthetic_size, args) if model else None
    buffer = Transitions(*(torch.cat(pair) for pair in zip(data, synthetic))) if model else data
    real_fraction, model_s = len(data.rewards) / len(buffer.rewards), time.time() - start_time
    # Reseeded: with no synthetic data the learners repeat the model-free run to the digit.
    seed_everything(args.seed)

    obs_mean, obs_std = data.observations.mean(0), data.observations.std(0) + 1e-3  # real data's

    def normalize(obs: torch.Tensor) -> torch.Tensor:
        return (obs - obs_mean) / obs_std

    # reward normalization for IQL (paper App. D), none for TD3+BC; the watch's range is the real
    # data's (the synthetic rewards are the model's)
    reward_scale = 1.0 if args.algo == "td3bc" else iql_reward_scale(dataset)
    bound = args.target_bound == "data"
    watch = TargetWatch(data.rewards * reward_scale, dataset.episode_ends, args.gamma, bound)
    if args.algo == "td3bc":  # in the model-free scripts' order: one seed draws the same weights
        actor, critic = Actor(obs_dim, act_dim).to(device), Critic(obs_dim, act_dim).to(device)
        actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    else:
        actor = TanhNormalActor(obs_dim, act_dim).to(device)
        critic, value = Critic(obs_dim, act_dim).to(device), mlp(obs_dim, 1).to(device)
        critic_target = copy.deepcopy(critic)
        value_optimizer = torch.optim.Adam(value.parameters(), lr=args.learning_rate)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate)

    algorithm = f"DA-{args.algo.upper()}" if model else {"td3bc": "TD3+BC", "iql": "IQL"}[args.algo]
    parts = {"actor": actor, "critic": critic, "critic_target": critic_target, "watch": watch,
             "actor_optimizer": actor_optimizer, "critic_optimizer": critic_optimizer}  # fmt: skip
    parts |= {"actor_target": actor_target} if args.algo == "td3bc" else {"value": value,
              "value_optimizer": value_optimizer}  # fmt: skip
    prefix = f"{dataset.name}__{args.exp_name}_{args.algo}__{args.seed}"
    run_dir, state = start_run(args, prefix, parts, device)
    if args.track:  # wandb mirrors the tensorboard scalars (CleanRL)
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=state["iterations_done"] + 1)  # no step twice
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    size = f"{len(data.rewards)} real and {len(buffer.rewards) - len(data.rewards)} synthetic"
    print(f"{algorithm} on {dataset.name} ({size} transitions), device {device}")

    evaluations, train_time, tick = state["evaluations"], state["train_time"], time.time()
    start_time -= state["wall_time_s"]  # a resumed run's clocks go on
    actor_loss = value_loss = torch.zeros((), device=device)  # 0 until first computed
    # One iteration: a batch of the buffer, real and synthetic transitions alike (SynthER's
    # augmentation); the one-step TD target, TD3+BC's or IQL's, clipped to the returns the data
    # allows (not in the paper: docs/decisions.md, "Bounded TD targets"); then --algo's updates.
    for iteration in range(state["iterations_done"] + 1, args.num_iterations + 1):
        # ALGO LOGIC: a batch of the augmented buffer, uniform over real and synthetic transitions
        index = torch.randint(len(buffer.rewards), (args.batch_size,), device=device)
        batch = Transitions(*(column[index] for column in buffer))
        obs, next_obs = normalize(batch.observations), normalize(batch.next_observations)

        with torch.no_grad():  # the one-step TD target y = r + gamma (1 - d) bootstrap, bounded
            if args.algo == "td3bc":  # bootstrap: min_i Q_bar_i(s', pi_bar(s') + clipped noise)
                noise = torch.randn_like(batch.actions) * args.policy_noise
                noise = noise.clamp(-args.noise_clip, args.noise_clip)
                next_action = (actor_target(next_obs) + noise).clamp(-1, 1)
                bootstrap = torch.min(*critic_target(next_obs, next_action))
            else:  # bootstrap: V(s'); V's own target: min_i Q_bar_i(s, a)
                bootstrap = value(next_obs).squeeze(-1)
                target_q = torch.min(*critic_target(obs, batch.actions))
            target = watch(batch.rewards * reward_scale + args.gamma * batch.continues * bootstrap)

        if args.algo == "iql":  # V: expectile regression on min_i Q_bar_i(s, a) (Eq. C.4)
            v = value(obs).squeeze(-1)
            value_loss = update(value_optimizer, expectile_loss(target_q - v, args.expectile))

        q1, q2 = critic(obs, batch.actions)  # both Q_phi_i regress to y
        critic_loss = update(critic_optimizer, F.mse_loss(q1, target) + F.mse_loss(q2, target))

        if args.algo == "td3bc" and iteration % args.policy_frequency == 0:  # delayed (TD3+BC)
            policy_action = actor(obs)
            q = critic(obs, policy_action)[0]
            bc_weight = args.alpha / q.abs().mean().detach()  # lambda = alpha / mean |Q|
            actor_loss = -bc_weight * q.mean() + F.mse_loss(policy_action, batch.actions)
            update(actor_optimizer, actor_loss)
            with torch.no_grad():  # one fused call for every parameter (torch's foreach kernels)
                targets = [*actor_target.parameters(), *critic_target.parameters()]
                torch._foreach_lerp_(targets, [*actor.parameters(), *critic.parameters()], args.tau)
        elif args.algo == "iql":  # advantage-weighted regression, exp(beta A) clipped (Eq. C.5)
            with torch.no_grad():
                weights = torch.exp(args.beta * (torch.min(q1, q2) - v)).clamp(max=args.max_weight)
            actor_loss = -(weights * actor.log_prob(obs, batch.actions)).mean()
            update(actor_optimizer, actor_loss)
            with torch.no_grad():  # the target critic, every iteration (Table D.1), in one call
                targets, sources = [*critic_target.parameters()], [*critic.parameters()]
                torch._foreach_lerp_(targets, sources, args.tau)

        if iteration % args.log_every == 0:
            speed = iteration / (train_time + time.time() - tick)
            mean_target, outside = watch.check(iteration)  # the raw targets since the last check
            scalars = {"losses/critic": critic_loss.item(), "losses/actor": actor_loss.item(),
                       "losses/value": value_loss.item(), "values/mean_raw_target": mean_target,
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
            returns = evaluate(actor, dataset.evaluation, args.eval_episodes, args.seed, obs_mean,
                               obs_std)  # fmt: skip
            scores = np.array([normalized_score(dataset.evaluation, r) for r in returns])
            mean_target, outside = watch.check(iteration)
            evaluations.append({
                "iteration": iteration, "return_mean": float(returns.mean()),
                "return_std": float(returns.std()), "normalized_mean": float(scores.mean()),
                "normalized_std": float(scores.std()), "mean_raw_target": mean_target,
                "target_outside_fraction": outside})  # fmt: skip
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
                "model_checkpoint": str(model_path) if model else None, "dwm_checkpoint": None,
                "config": vars(args), "synthetic_size": len(buffer.rewards) - len(data.rewards),
                "real_fraction": real_fraction, "model_s": model_s, "iterations_done": iteration,
                "evaluations": evaluations, "iterations_per_second": iteration / train_time,
                "cpu_time_s": state["cpu_time_s"] + time.process_time(),  # all sittings' CPU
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
