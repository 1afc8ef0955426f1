"""OneStep-TD3BC / -IQL / -PQL: model-based value expansion (MVE) on a one-step Gaussian model.

The paper's one-step baseline: the dynamics model of App. B is trained (or loaded from disk); the
imagined trajectory then alternates it and the current policy from the dataset's (s_t, a_t) (App. C,
end), and the critic regresses to the H-step MVE target (Feinberg et al. 2018). The offline
reinforcement learning (RL) algorithms: TD3+BC, TD3 (twin delayed deep deterministic policy
gradient) with a behavior cloning (BC) term in the actor's loss; implicit Q-learning (IQL); and
pessimistic Q-learning (PQL), IQL with a mean squared error (MSE) value loss and rewards lowered
by the model's uncertainty. `benchmarks/prediction_error.py` compares the model's per-step
prediction error with a Diffusion World Model's (DWM) on the same held-out windows (paper App. E).

    python onestep_mve.py --env hopper-medium-v2 --algo iql --horizon 3
    python onestep_mve.py --env hopper-medium-v2 --holdout-fraction 0.05 --model-only   # the model

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; `GaussianDynamics`, `imagined_rollout` and the
three learners' networks (`# ALGO LOGIC`); `main`, the model's training and the loop; then the
copied blocks: data, utilities, the held-out episodes, the target watch (the bound on every
temporal-difference (TD) target, and its alarm), evaluation, resume."""

from __future__ import annotations

import contextlib
import copy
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
    exp_name: str = "onestep_mve"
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
    """root folder of run directories; dynamics checkpoints go to {output-dir}/onestep"""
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
    """fraction of episodes the dynamics model does not train on (the same ones as the DWM's)"""
    # --- one-step dynamics model (paper App. B) ---
    model_checkpoint: str | None = None
    """one-step model, trained here when missing (None: {output-dir}/onestep/{dataset}.pt)"""
    model_iterations: int = 1_000_000
    """training iterations of the dynamics model (the paper's value)"""
    model_batch_size: int = 256
    """transitions per dynamics-model batch (paper: not given)"""
    model_learning_rate: float = 1e-4
    """Adam learning rate of the dynamics model (the paper's value)"""
    model_only: bool = False
    """train (or find) the dynamics model and stop (the first stage of a sweep)"""
    # --- offline RL with MVE (paper App. C end, D.3) ---
    algo: Literal["td3bc", "iql", "pql"] = "iql"
    """OneStep-TD3BC, OneStep-IQL or OneStep-PQL"""
    horizon: int = 3
    """H, imagined steps in the MVE target (paper: 1 to 5 for one-step models)"""
    num_iterations: int = 200_000
    """RL iterations (paper: 2e5 for one-step methods)"""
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
    kappa: float = 0.1
    """PQL: pessimism coefficient of the uncertainty penalty (the paper searches 0.01, 0.1, 1)"""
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
    "holdout_fraction": "[0, 1)", "model_iterations": "[1, inf)", "model_batch_size": "[1, inf)",
    "model_learning_rate": "(0, inf)", "horizon": "[1, inf)", "num_iterations": "[1, inf)",
    "batch_size": "[1, inf)", "gamma": "[0, 1)", "learning_rate": "(0, inf)", "tau": "(0, 1]",
    "policy_noise": "[0, inf)", "noise_clip": "[0, inf)", "policy_frequency": "[1, inf)",
    "alpha": "[0, inf)", "expectile": "(0, 1)", "beta": "[0, inf)", "max_weight": "(0, inf)",
    "kappa": "[0, inf)", "eval_every": "[1, inf)", "eval_episodes": "[1, inf)",
    "log_every": "[1, inf)",
}  # fmt: skip


# ALGO LOGIC: OneStep-MVE (paper App. B and C); after `main`, the copied blocks: the infrastructure.


class Transitions(NamedTuple):
    """The dataset's transitions, on the device."""

    observations: torch.Tensor  # (N, obs_dim), dataset units
    actions: torch.Tensor  # (N, act_dim)
    rewards: torch.Tensor  # (N,)
    next_observations: torch.Tensor  # (N, obs_dim)


def terminated(task: str, obs: torch.Tensor) -> torch.Tensor:
    """The env's own termination rule on observations [qpos[1:], qvel] (gymnasium's hopper_v4.py
    and walker2d_v4.py `is_healthy`): True where the episode would end. HalfCheetah never ends."""
    z, angle = obs[..., 0], obs[..., 1]
    if task == "hopper":
        healthy = (obs[..., 1:].abs() < 100).all(-1) & (z > 0.7) & (angle.abs() < 0.2)
    elif task == "walker2d":
        healthy = (z > 0.8) & (z < 2.0) & (angle.abs() < 1.0)
    else:
        healthy = torch.ones_like(z, dtype=torch.bool)
    return ~healthy


def mlp(in_dim: int, out_dim: int, hidden: int = 256, layers: int = 3) -> nn.Sequential:
    """A multilayer perceptron (MLP) of `layers` linear layers, the `layers - 1` hidden ones of
    `hidden` ReLU units: 3 layers (two hidden) for actors and critics (the original TD3+BC and IQL
    networks, paper App. D), 4 (three hidden) for the dynamics model (App. B)."""
    sizes = [in_dim] + [hidden] * (layers - 1)
    hidden_layers = [m for a, b in itertools.pairwise(sizes) for m in (nn.Linear(a, b), nn.ReLU())]
    return nn.Sequential(*hidden_layers, nn.Linear(sizes[-1], out_dim))


class GaussianDynamics(nn.Module):
    """f(s_{t+1}, r_t | s_t, a_t) = N(mu, diag(sigma^2)), mean and variance heads each a 4-layer MLP
    of 256 ReLU units, SoftPlus on the variance (paper App. B, after MOReL). Inputs and targets are
    standardized with the training data's statistics. The target is (s_{t+1} - s_t, r_t), the state
    change, as MOPO and MBPO predict it (the same Gaussian; decisions.md, "One-step model")."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        in_dim, out_dim = config["obs_dim"] + config["act_dim"], config["obs_dim"] + 1
        self.mean_net = mlp(in_dim, out_dim, layers=4)
        self.variance_net = mlp(in_dim, out_dim, layers=4)
        for name, size in (("input_mean", in_dim), ("input_std", in_dim), ("target_mean", out_dim),
                           ("target_std", out_dim)):  # fmt: skip
            self.register_buffer(name, torch.zeros(size))

    def forward(self, states: torch.Tensor, actions: torch.Tensor):
        """Mean and variance of the standardized target."""
        x = (torch.cat([states, actions], dim=-1) - self.input_mean) / self.input_std
        return self.mean_net(x), F.softplus(self.variance_net(x)) + 1e-6

    def sample(self, states: torch.Tensor, actions: torch.Tensor):
        """s_hat_{t+1}, r_hat_t in dataset units, and sigma in standardized units (PQL's)."""
        mean, variance = self(states, actions)
        target = mean + variance.sqrt() * torch.randn_like(mean)
        target = target * self.target_std + self.target_mean
        return states + target[:, :-1], target[:, -1], variance.sqrt()


def gaussian_nll(mean, variance, target) -> torch.Tensor:
    """The negative log-likelihood (NLL) -log N(target; mean, diag(variance)), averaged over the
    batch: the model's loss (App. B)."""
    nll = math.log(2 * math.pi) + variance.log() + (target - mean).pow(2) / variance
    return 0.5 * nll.sum(-1).mean()


def train_dynamics(dataset: Dataset, data: Transitions, train, heldout: np.ndarray, args: Args):
    """Maximum likelihood on the training transitions with Adam (paper App. B)."""
    config = {"dataset": dataset.name, "obs_dim": data.observations.shape[1],
              "act_dim": data.actions.shape[1], "heldout_episodes": heldout.tolist()}  # fmt: skip
    model = GaussianDynamics(config).to(data.actions.device)
    inputs = torch.cat([data.observations, data.actions], dim=-1)[train]
    model.input_mean.copy_(inputs.mean(0))
    model.input_std.copy_(inputs.std(0) + 1e-3)
    targets = torch.cat([data.next_observations - data.observations, data.rewards[:, None]], -1)
    model.target_mean.copy_(targets[train].mean(0))
    model.target_std.copy_(targets[train].std(0) + 1e-3)
    targets = (targets - model.target_mean) / model.target_std  # standardized once, for all batches
    optimizer = torch.optim.Adam(model.parameters(), lr=args.model_learning_rate)
    start, loss_sum, loss_count = time.time(), torch.zeros((), device=data.actions.device), 0
    for iteration in range(1, args.model_iterations + 1):
        index = train[torch.randint(len(train), (args.model_batch_size,), device=train.device)]
        loss = gaussian_nll(*model(data.observations[index], data.actions[index]), targets[index])
        update(optimizer, loss)
        loss_sum, loss_count = loss_sum + loss.detach(), loss_count + 1
        if iteration % args.log_every == 0 or iteration == args.model_iterations:
            mean_loss = loss_sum.item() / loss_count
            nan = f"dynamics loss is {mean_loss} at iteration {iteration}"
            require(math.isfinite(mean_loss), f"{nan}; lower --model-learning-rate")
            speed = iteration / (time.time() - start)
            print(f"dynamics iteration {iteration}/{args.model_iterations} | {speed:.0f} it/s | "
                  f"NLL {mean_loss:.3f}")  # fmt: skip
            loss_sum, loss_count = torch.zeros((), device=data.actions.device), 0
    return model.eval().requires_grad_(False)


def load_dynamics(path: Path, dataset: Dataset, device: torch.device) -> GaussianDynamics:
    """A one-step model written by this script; one of other data or other sizes is refused."""
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
    except Exception as error:  # noqa: BLE001 - a corrupt file can fail in any unpickling step
        sys.exit(f"error: {path} is not a one-step model checkpoint ({type(error).__name__}); "
                 "delete it to retrain")  # fmt: skip
    trained_on, name = config["dataset"], dataset.name
    require(trained_on == name, f"{path} was trained on {trained_on!r}, not {name!r}; retrain it")
    dims = (config["obs_dim"], config["act_dim"])
    data_dims = (dataset.observations.shape[1], dataset.actions.shape[1])
    require(dims == data_dims, f"{path} has (obs, act) sizes {dims}, the data {data_dims}")
    model = GaussianDynamics(config).to(device)
    model.load_state_dict(checkpoint["model"])
    return model.eval().requires_grad_(False)


def imagined_rollout(dynamics: GaussianDynamics, policy, states, actions, horizon: int, task: str):
    """Standard MVE rollout: the dataset's (s_t, a_t), then a_{t+h} = pi(s_hat_{t+h}) (App. C).

    Returns rewards r_hat_t..r_hat_{t+H-1} (batch, H), continues (batch, H), states
    s_hat_{t+1..t+H} (batch, H, obs_dim) and sigma norms (batch, H). continues[:, h] = 0 where
    s_hat_{t+h+1} breaks the env's termination rule: the target stops at predicted terminals.
    """
    steps = []  # (reward, continue, state, sigma norm) of each step
    for h in range(horizon):
        if h > 0:
            actions = policy(states)
        states, reward, sigma = dynamics.sample(states, actions)
        steps.append((reward, 1.0 - terminated(task, states).float(), states, sigma.norm(dim=-1)))
    return tuple(torch.stack(x, 1) for x in zip(*steps))


def mve_target(rewards, continues, bootstrap, gamma: float) -> torch.Tensor:
    """H-step MVE target y = sum_h gamma^h r_{t+h} + gamma^H Q(s_{t+H}) (Feinberg et al. 2018;
    paper Sec. 4.2). rewards, continues (batch, H); past a terminal nothing more is added."""
    target = bootstrap
    for h in reversed(range(rewards.shape[1])):  # y_h = r_h + gamma * c_h * y_{h+1}
        target = rewards[:, h] + gamma * continues[:, h] * target
    return target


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

    def distribution(self, obs: torch.Tensor) -> TransformedDistribution:
        std = self.log_std.clamp(-5, 2).exp()  # unvalidated: a check is a GPU sync per call
        normal = torch.distributions.Normal(self.net(obs), std, validate_args=False)
        return TransformedDistribution(normal, TanhTransform(cache_size=1), validate_args=False)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) of dataset actions, with the tanh change of variables. Actions are first
        pulled inside |a| <= 0.999: soft actor-critic policies' data lies on the bound (atanh is
        infinite), and at 1 - 1e-6 (atanh 7.25) a few actions would dominate the actor's loss."""
        return self.distribution(obs).log_prob(action.clamp(-0.999, 0.999)).sum(-1)


class Critic(nn.Module):
    """Twin Q networks."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def expectile_loss(difference: torch.Tensor, expectile: float) -> torch.Tensor:
    """L(u) = |expectile - 1(u < 0)| u^2, the paper's L^tau (Eq. C.4)."""
    return (torch.abs(expectile - (difference < 0).float()) * difference.pow(2)).mean()


def iql_reward_scale(dataset: Dataset) -> float:
    """IQL's reward scale, 1000 / (max - min episode return) (Kostrikov et al.'s for locomotion),
    applied here to every task, the mazes too (docs/decisions.md, "The mazes")."""
    returns = [segment.sum() for segment in np.split(dataset.rewards, dataset.episode_ends[:-1])]
    return 1000.0 / max(max(returns) - min(returns), 1e-6)


def update(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> torch.Tensor:  # one Adam step
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss  # for the log


def soft_update(net: nn.Module, target_net: nn.Module, tau: float) -> None:
    with torch.no_grad():  # one fused call for every parameter (torch's foreach kernels)
        torch._foreach_lerp_([*target_net.parameters()], [*net.parameters()], tau)


def main(args: Args) -> None:
    """OneStep-MVE: the dynamics model (trained or loaded), then the learner's loop."""
    check_args(args, ARG_INTERVALS)
    device = resolve_device(args.device)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    require(dataset.eval_env != "", NO_ANTMAZE_ENV)  # before training: the runs evaluate
    obs_dim, act_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    columns = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations)
    data = Transitions(*(torch.as_tensor(column, device=device) for column in columns))

    # The one-step dynamics model: loaded from disk when it exists, else trained and saved (App. B).
    model_path = Path(args.model_checkpoint or f"{args.output_dir}/onestep/{dataset.name}.pt")
    folder = model_path.is_dir()
    require(not folder, f"--model-checkpoint {model_path} is a folder; name the .pt file")
    modelled = model_path.exists() or not args.resume  # a run to resume made its model first
    require(modelled, f"--resume but no run here: no model at {model_path}; start anew")
    if model_path.exists():
        dynamics = load_dynamics(model_path, dataset, device)
        print(f"loaded the one-step model {model_path}")
    else:
        heldout = heldout_episodes(len(dataset.episode_ends), args.holdout_fraction)
        lengths = np.diff(dataset.episode_ends, prepend=0)
        episode_of_step = np.repeat(np.arange(len(dataset.episode_ends)), lengths)
        train = torch.as_tensor(np.flatnonzero(~np.isin(episode_of_step, heldout)), device=device)
        print(f"training the one-step model on {len(train)} transitions ({len(heldout)} held-out "
              "episodes)")  # fmt: skip
        dynamics = train_dynamics(dataset, data, train, heldout, args)
        save_atomically({"config": dynamics.config, "model": dynamics.state_dict()}, model_path)
        print(f"wrote {model_path}")
    if args.model_only:
        sys.exit(0)

    obs_mean, obs_std = data.observations.mean(0), data.observations.std(0) + 1e-3
    # reward normalization for IQL and PQL (paper App. D), none for TD3+BC
    reward_scale = 1.0 if args.algo == "td3bc" else iql_reward_scale(dataset)
    bound = args.target_bound == "data"
    watch = TargetWatch(data.rewards * reward_scale, dataset.episode_ends, args.gamma, bound)

    def normalize(obs: torch.Tensor) -> torch.Tensor:
        return (obs - obs_mean) / obs_std

    critic = Critic(obs_dim, act_dim).to(device)
    critic_target = copy.deepcopy(critic)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate)
    if args.algo == "td3bc":
        actor = DeterministicActor(obs_dim, act_dim).to(device)
        actor_target = copy.deepcopy(actor)
    else:
        actor = TanhNormalActor(obs_dim, act_dim).to(device)
        value = mlp(obs_dim, 1).to(device)
        value_optimizer = torch.optim.Adam(value.parameters(), lr=args.learning_rate)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)

    def rollout_policy(states: torch.Tensor) -> torch.Tensor:  # TD3+BC's action, IQL/PQL's a sample
        inputs = normalize(states)
        return actor(inputs) if args.algo == "td3bc" else actor.distribution(inputs).sample()

    parts = {"actor": actor, "critic": critic, "critic_target": critic_target, "watch": watch,
             "actor_optimizer": actor_optimizer, "critic_optimizer": critic_optimizer}  # fmt: skip
    parts |= {"actor_target": actor_target} if args.algo == "td3bc" else {"value": value,
              "value_optimizer": value_optimizer}  # fmt: skip
    run_dir, state = start_run(args, f"{dataset.name}__{args.exp_name}__{args.seed}", parts, device)
    if args.track:  # wandb mirrors the tensorboard scalars (CleanRL)
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=state["iterations_done"] + 1)  # no step twice
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    algorithm, size = f"OneStep-{args.algo.upper()}", f"{len(data.rewards)} transitions"
    print(f"{algorithm} on {dataset.name} ({size}), H = {args.horizon}, device {device}")

    evaluations, train_time = state["evaluations"], state["train_time"]
    actor_loss, value_loss = torch.zeros((), device=device), torch.zeros((), device=device)
    start_time, tick = time.time() - state["wall_time_s"], time.time()  # resumed: the clocks go on
    # One iteration: a batch of dataset pairs (s_t, a_t); H steps from each by the one-step model
    # and the current policy (MVE), the rewards lowered by the model's uncertainty for PQL
    # (decisions.md, "OneStep-PQL's penalty"); the H-step target of them and the critic (TD3+BC) or
    # V (IQL, PQL) at the last state, clipped to the returns the data allows (the bound, not in the
    # paper: docs/decisions.md, "Bounded TD targets"); then --algo's updates.
    for iteration in range(state["iterations_done"] + 1, args.num_iterations + 1):
        index = torch.randint(len(data.rewards), (args.batch_size,), device=device)
        batch = Transitions(*(column[index] for column in data))
        obs = normalize(batch.observations)

        with torch.no_grad():  # MVE: H steps of the model and the current policy from (s_t, a_t)
            rewards, continues, future_states, uncertainty = imagined_rollout(
                dynamics, rollout_policy, *batch[:2], args.horizon, dataset.task)  # fmt: skip
            rewards = rewards * reward_scale
            if args.algo == "pql":  # MOPO's penalty r~ = r_hat - kappa u(s, a), u = ||sigma||
                rewards = rewards - args.kappa * uncertainty
            last_obs = normalize(future_states[:, -1])
            if args.algo == "td3bc":  # target policy smoothing (TD3)
                noise = torch.randn_like(batch.actions) * args.policy_noise
                noise = noise.clamp(-args.noise_clip, args.noise_clip)
                last_action = (actor_target(last_obs) + noise).clamp(-1, 1)
                bootstrap = torch.min(*critic_target(last_obs, last_action))
            else:
                bootstrap = value(last_obs).squeeze(-1)
                target_q = torch.min(*critic_target(obs, batch.actions))
            target = watch(mve_target(rewards, continues, bootstrap, args.gamma))

        if args.algo != "td3bc":  # V: expectile regression (IQL) or MSE (PQL) on min_i Q_bar_i
            v = value(obs).squeeze(-1)
            if args.algo == "iql":
                value_loss = update(value_optimizer, expectile_loss(target_q - v, args.expectile))
            else:
                value_loss = update(value_optimizer, F.mse_loss(v, target_q))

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
            results = {"algorithm": algorithm, "dataset": dataset.name, "config": vars(args),
                       "evaluation": dataset.evaluation, "model_checkpoint": str(model_path),
                       "dwm_checkpoint": None, "iterations_done": iteration,
                       "evaluations": evaluations, "iterations_per_second": iteration / train_time,
                       "cpu_time_s": state["cpu_time_s"] + time.process_time(),  # all sittings' CPU
                       "wall_time_s": time.time() - start_time, **watch.report()}  # fmt: skip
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
