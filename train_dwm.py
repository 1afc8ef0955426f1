"""Train the Diffusion World Model (DWM) on a D4RL dataset: the checkpoint the RL scripts load.

The DWM is a conditional diffusion model of a length-T window of the future given the return-to-go
(RTG) g_t: p(r_t, s_{t+1}, r_{t+1}, ..., s_{t+T-1}, r_{t+T-1} | s_t, a_t, g_t) (paper Sec. 4.1,
Alg. 1, A). The reinforcement learning (RL) scripts sample futures from its checkpoint: an
exponential moving average (EMA) of the trained weights.

    python train_dwm.py --env hopper-medium-v2
    python train_dwm.py --env hopper-medium-v2 --prediction-error   # per-step MSE, held-out data

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; the presets, `diffusion_loss` of Alg. 1 (the
`dwm-loss` block), the normalizers (states by their cumulative distribution function (CDF) or by
mean and std) and `prediction_error` (`# ALGO LOGIC`); `main`, whose loop is Alg. 1's; then the
copied blocks the RL scripts share: data (cut into episodes, at seams too, as the code of
implicit Q-learning (IQL) does), the DWM itself (`dwm-network`: `TemporalUnet`,
`DiffusionWorldModel` with its normalizers and inpainting; `dwm-sampler`, Alg. 2), utilities, and
the training windows with their RTG (`dwm-windows`)."""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import os
import random
import sys
import tempfile
import time
import urllib.request
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import gymnasium as gym
import h5py
import numpy as np
import torch
import tyro
from torch import nn
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    # --- experiment ---
    exp_name: str = "train_dwm"
    """name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment; on a CPU the same seed repeats the run, on CUDA not to the digit"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where to train: `auto` takes CUDA when it is available"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "dwm"
    """the wandb project name"""
    output_dir: str = "runs"
    """root folder of run directories and DWM checkpoints"""
    checkpoint: str | None = None
    """the DWM checkpoint to write (or read) (None: {output-dir}/dwm/{dataset}.pt)"""
    resume: bool = False
    """continue an interrupted run from the training state saved beside the checkpoint"""
    checkpoint_every: int = 10_000
    """write the checkpoint and the training state every this many iterations"""
    log_every: int = 1_000
    """print progress and log scalars every this many iterations"""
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
    """fraction of episodes kept out of training for --prediction-error (the paper trains on all)"""
    # --- DWM (paper App. A) ---
    sequence_length: int = 8
    """T, length of the modelled window (the paper's value)"""
    diffusion_steps: int = 5
    """K, diffusion steps of training (the paper's value)"""
    preset: Literal["paper", "small"] = "paper"
    """`paper`: the paper's DWM; `small`: a U-Net of dim 32 predicting x0 of standardized states"""
    prediction: Literal["epsilon", "x0"] | None = None
    """what the U-Net predicts: the noise (paper Eq. 1) or the clean window x0 (None: preset's)"""
    state_normalizer: Literal["cdf", "gaussian"] | None = None
    """states by their marginal CDF (to [-1, 1]) or by mean and std (None: the preset's)"""
    p_uncond: float = 0.25
    """probability of the null RTG condition in training, for classifier-free guidance (paper)"""
    gamma: float = 0.99
    """discount of the return-to-go (the paper's value)"""
    batch_size: int = 64
    """windows per training batch (the paper's value)"""
    learning_rate: float = 1e-4
    """Adam learning rate (the paper's value)"""
    num_iterations: int = 2_000_000
    """training iterations (the paper's value)"""
    ema_every: int = 10
    """update the EMA weights every this many iterations (the paper's value)"""
    ema_decay: float = 0.995
    """EMA decay (the paper's value)"""
    ema_start: int = 2_000
    """the EMA copies the weights until this iteration (Decision Diffuser's; the paper is silent)"""
    # --- world-model quality (paper App. E, prediction error analysis) ---
    prediction_error: bool = False
    """instead of training: per-step observation and reward MSE of DWM samples, held-out windows"""
    prediction_windows: int = 100
    """held-out windows to sample for --prediction-error (paper: 100 sequences per model)"""
    guidance: float = 1.2
    """classifier-free guidance weight omega for --prediction-error (Decision Diffuser's 1.2)"""
    sampling_steps: int = 3
    """N, stride-sampling steps for --prediction-error (the paper's value)"""
    temperature: float = 0.5
    """noise temperature alpha of sampling (the paper's value)"""


# The range of every numeric flag, checked before any work (`check_args`).
ARG_INTERVALS = {
    "checkpoint_every": "[1, inf)", "log_every": "[1, inf)", "holdout_fraction": "[0, 1)",
    "sequence_length": "[2, inf)", "diffusion_steps": "[1, inf)", "p_uncond": "[0, 1]",
    "gamma": "[0, 1]", "batch_size": "[1, inf)", "learning_rate": "(0, inf)",
    "num_iterations": "[1, inf)", "ema_every": "[1, inf)", "ema_decay": "[0, 1]",
    "ema_start": "[0, inf)", "prediction_windows": "[1, inf)", "guidance": "[0, inf)",
    "sampling_steps": "[1, inf)", "temperature": "[0, inf)",
}  # fmt: skip


# ALGO LOGIC: training the DWM (paper Alg. 1, App. A); the copied blocks after `main` are
# the network, the sampler and the data.

# U-Net dim and multipliers, prediction target and state normalizer of each preset. `paper` is the
# paper's DWM (App. A: as Decision Diffuser); `small` reads the U-Net's output as x0 and
# standardizes states, which learns a useful DWM in far fewer iterations on a CPU (BENCHMARKS.md).
PRESETS = {"paper": (128, (1, 4, 8), "epsilon", "cdf"), "small": (32, (1, 2, 4), "x0", "gaussian")}


# --- copied block: dwm-loss (keep identical in every script) ---
def normalize_rewards(model: DiffusionWorldModel, rewards: torch.Tensor) -> torch.Tensor:
    """Rewards min-max to [-1, 1] (the DWM's preprocessing; `unnormalize_rewards` inverts it)."""
    low, high = model.reward_range
    return 2 * (rewards - low) / (high - low).clamp(min=1e-6) - 1


def regression_target(model: DiffusionWorldModel, x0, noise) -> torch.Tensor:
    """What the U-Net learns to output for x_k = sqrt(abar) x0 + sqrt(1 - abar) noise: the noise
    (paper Eq. 1) or x0 (the small preset), as `estimate_x0` reads it."""
    return noise if model.prediction == "epsilon" else x0


def window_tensors(model: DiffusionWorldModel, windows: Windows, device: torch.device):
    """The whole step table in the model's space, (rows, transition_dim), and the RTG per row."""
    columns = (windows.states, windows.actions, windows.rewards, windows.terminated, windows.rtg)
    states, actions, rewards, terminated, rtg = (torch.as_tensor(x, device=device) for x in columns)
    rewards, flags = normalize_rewards(model, rewards)[:, None], terminated.float()[:, None] * 2 - 1
    return torch.cat([model.normalize_states(states), actions, rewards, flags], dim=1), rtg


def diffusion_loss(model: DiffusionWorldModel, x0, rtg, p_uncond: float) -> torch.Tensor:
    """Denoising loss with classifier-free guidance (paper Eq. 1, Alg. 1; noise or x0 as target).

    The network sees what sampling will show it: the known entries of x_k are the ones the sampler
    inpaints, built by the same `known_values` from s_t and a_t alone (so no future action of the
    data ever enters); they are given, so not in the loss (docs/decisions.md, "Window layout").
    """
    batch = len(x0)
    k = torch.randint(1, len(model.alpha_bar), (batch,), device=x0.device)  # k uniform in 1..K
    alpha_bar = model.alpha_bar[k][:, None, None]
    noise = torch.randn_like(x0)
    action = x0[:, 0, model.obs_dim : model.obs_dim + model.act_dim]
    known_values = model.known_values(x0[:, 0, : model.obs_dim], action)
    x_k = model.inpaint(alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise, known_values)
    use_rtg = (torch.rand(batch, 1, device=x0.device) >= p_uncond).float()  # b ~ Bernoulli(p)
    output = model.unet(x_k, k, rtg[:, None], action, use_rtg)
    return ((output - regression_target(model, x0, noise)) ** 2).flatten(1)[:, model.unknown].mean()


# --- end copied block ---


def fit_normalizers(model: DiffusionWorldModel, windows: Windows) -> None:
    """State quantiles (the CDF normalizer) or mean and std, and the reward range, from the data's
    real steps (not the absorbing padding); then each entry's range in the model's space."""
    states, rewards = windows.states[windows.real], windows.rewards[windows.real]
    levels = np.linspace(0, 1, model.state_quantiles.shape[1])
    model.state_quantiles.copy_(torch.as_tensor(np.quantile(states, levels, axis=0).T))
    model.state_mean.copy_(torch.as_tensor(states.mean(0)))
    model.state_std.copy_(torch.as_tensor(states.std(0) + 1e-3))
    model.reward_range.copy_(torch.tensor([rewards.min(), rewards.max()]))
    rows = window_tensors(model, windows, model.state_mean.device)[0]
    model.x0_low.copy_(rows.min(0).values)
    model.x0_high.copy_(rows.max(0).values)


def prediction_error(model: DiffusionWorldModel, windows: Windows, args: Args, device) -> dict:
    """Per-step MSE of DWM samples against held-out windows, in dataset units (paper App. E, Table
    E.1). As in the paper: a window (s_t, ..., s_{t+T-1}) inside one held-out episode; the DWM is
    given s_t, the true a_t and the window's true RTG; step 1 is s_t itself (error 0) and r_t."""
    episodes = model.config["heldout_episodes"]
    heldout = np.flatnonzero(np.isin(windows.episodes, episodes) & windows.inside)
    require(len(heldout) > 0, "this checkpoint has no held-out windows; use --holdout-fraction")
    count = min(args.prediction_windows, len(heldout))
    chosen = np.random.default_rng(args.seed).choice(heldout, count, replace=False)
    rows = windows.starts[chosen][:, None] + np.arange(model.horizon)  # (windows, T)
    true_states, true_rewards, actions, rtg = (
        torch.as_tensor(column, device=device)
        for column in (windows.states[rows], windows.rewards[rows], windows.actions[rows[:, 0]],
                       windows.rtg[rows[:, 0]])
    )  # fmt: skip
    futures = sample_futures(model, true_states[:, 0], actions, rtg, args.guidance,
                             args.sampling_steps, args.temperature)  # fmt: skip
    observation_mse = ((futures.states - true_states) ** 2).mean(dim=2)  # (windows, T)
    reward_mse = (futures.rewards - true_rewards) ** 2
    return {
        "dataset": model.config["dataset"], "windows": len(chosen),
        "window_starts": windows.starts[chosen].tolist(), "guidance": args.guidance,
        "sampling_steps": args.sampling_steps, "temperature": args.temperature,
        "units": "dataset units (raw observations and rewards)",
        "steps": list(range(1, model.horizon + 1)),
        "observation_mse": observation_mse.mean(0).tolist(),
        "observation_mse_std": observation_mse.std(0).tolist(),
        "reward_mse": reward_mse.mean(0).tolist(), "reward_mse_std": reward_mse.std(0).tolist(),
    }  # fmt: skip


def main(args: Args) -> None:
    """Train the DWM on the dataset (Alg. 1), or with --prediction-error measure one."""
    check_args(args, ARG_INTERVALS)
    halvings = 2 ** (len(PRESETS[args.preset][1]) - 1)  # the U-Net halves the window this often
    multiple = args.sequence_length % halvings == 0
    unet = f"the {args.preset} U-Net"
    require(multiple, f"--sequence-length must be a multiple of {halvings} for {unet}")
    folder = bool(args.checkpoint) and Path(args.checkpoint).is_dir()
    require(not folder, f"--checkpoint {args.checkpoint} is a folder; name the .pt file to write")
    device = resolve_device(args.device)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    default_path = default_checkpoint_path(args.output_dir, dataset.name)
    checkpoint_path = Path(args.checkpoint) if args.checkpoint else default_path
    if args.prediction_error:
        model = load_dwm_checkpoint(checkpoint_path, dataset, device)
        K = len(model.alpha_bar) - 1
        k_ok = args.sampling_steps <= K
        require(k_ok, f"--sampling-steps must be at most the checkpoint's K = {K}")
        windows = build_windows(dataset, model.horizon, model.config["gamma"])
        report = prediction_error(model, windows, args, device)
        report_path = checkpoint_path.with_suffix(".prediction_error.json")
        save_atomically(report, report_path)
        print(f"DWM prediction error on {report['windows']} held-out windows of {dataset.name} "
              f"({report['units']})")  # fmt: skip
        print(f"{'step':>4} {'observation MSE':>16} {'reward MSE':>12}")
        for step, obs_mse, reward_mse in zip(report["steps"], report["observation_mse"],
                                             report["reward_mse"]):  # fmt: skip
            print(f"{step:>4} {obs_mse:>16.4f} {reward_mse:>12.6f}")
        means = np.mean(report["observation_mse"]), np.mean(report["reward_mse"])
        print(f"mean {means[0]:>16.4f} {means[1]:>12.6f}\nwrote {report_path}")
        sys.exit(0)

    windows = build_windows(dataset, args.sequence_length, args.gamma)
    heldout = heldout_episodes(len(dataset.episode_ends), args.holdout_fraction)
    train_windows = np.flatnonzero(~np.isin(windows.episodes, heldout))
    split = f"{len(heldout)} of {len(dataset.episode_ends)} episodes held out"
    require(len(train_windows) > 0, f"{dataset.name} has no window of {args.sequence_length} "
            f"steps to train on ({split}, and one cut by a timeout must be at least T long); "
            "lower --sequence-length or --holdout-fraction")  # fmt: skip
    dim, dim_mults, prediction, state_normalizer = PRESETS[args.preset]
    config = {
        "dataset": dataset.name, "task": dataset.task, "eval_env": dataset.eval_env,
        "obs_dim": dataset.observations.shape[1], "act_dim": dataset.actions.shape[1],
        "sequence_length": args.sequence_length, "diffusion_steps": args.diffusion_steps,
        "dim": dim, "dim_mults": list(dim_mults), "prediction": args.prediction or prediction,
        "state_normalizer": args.state_normalizer or state_normalizer, "num_quantiles": 1001,
        "gamma": args.gamma, "rtg_scale": TASKS[dataset.task]["rtg_scale"],
        "heldout_episodes": heldout.tolist(),
    }  # fmt: skip
    model = DiffusionWorldModel(config).to(device)
    fit_normalizers(model, windows)
    ema = DiffusionWorldModel(config).to(device).requires_grad_(False)
    ema.load_state_dict(model.state_dict())
    optimizer = torch.optim.Adam(model.unet.parameters(), lr=args.learning_rate)
    rows, rtg_rows = window_tensors(model, windows, device)
    starts = torch.as_tensor(windows.starts[train_windows], device=device)
    offsets = torch.arange(args.sequence_length, device=device)

    state_path, start_iteration = checkpoint_path.with_suffix(".resume.pt"), 0
    if args.resume:
        require(state_path.exists(), f"--resume but no training state at {state_path}; start anew")
        state = torch.load(state_path, map_location="cpu", weights_only=True)  # to the device below
        same = state["config"] == config
        require(same, f"{state_path} was made with other data or settings; rerun without --resume")
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        if device.type == "cuda" and "cuda_rng" in state:  # one made on a CPU keeps its CUDA seed
            torch.cuda.set_rng_state(state["cuda_rng"])
        start_iteration = state["iteration"]
        print(f"resuming from iteration {start_iteration} of {state_path}")
    more = start_iteration < args.num_iterations
    require(more, f"{state_path} is at iteration {start_iteration}; raise --num-iterations")

    run_name = f"{dataset.name}__{args.exp_name}__{args.seed}__{int(time.time())}"
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(f"{args.output_dir}/{run_name}")
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    num_parameters = sum(p.numel() for p in model.unet.parameters())
    preset = f"{args.preset} preset, predicts {config['prediction']}"
    print(f"DWM on {dataset.name}: {len(train_windows)} training windows, {len(heldout)} held-out "
          f"episodes, {num_parameters / 1e6:.2f}M parameters ({preset}, "
          f"{config['state_normalizer']} states), device {device}")  # fmt: skip

    def save(iteration: int) -> None:
        """The EMA DWM that the RL scripts load, and the training state of --resume beside it."""
        save_atomically({"config": config, "model": ema.state_dict(), "iteration": iteration},
                        checkpoint_path)  # fmt: skip
        training_state = {"config": config, "model": model.state_dict(), "ema": ema.state_dict(),
                          "iteration": iteration, "optimizer": optimizer.state_dict(),
                          "torch_rng": torch.get_rng_state()}  # fmt: skip
        if device.type == "cuda":
            training_state["cuda_rng"] = torch.cuda.get_rng_state()
        save_atomically(training_state, state_path)

    start_time, loss_sum, loss_count = time.time(), torch.zeros((), device=device), 0
    # One iteration: a batch of length-T windows; a diffusion step k and noise for each, the loss on
    # the entries sampling is not given (s_t, a_t are inpainted), the RTG dropped with --p-uncond
    # for classifier-free guidance; one Adam step, and every --ema-every the EMA used to sample.
    for iteration in range(start_iteration + 1, args.num_iterations + 1):
        # ALGO LOGIC (paper Alg. 1): a batch of windows, the denoising loss, one Adam step
        batch = starts[torch.randint(len(starts), (args.batch_size,), device=device)]
        x0 = rows[batch[:, None] + offsets]  # (batch, T, transition_dim)
        loss = diffusion_loss(model, x0, rtg_rows[batch], args.p_uncond)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        loss_sum, loss_count = loss_sum + loss.detach(), loss_count + 1

        if iteration % args.ema_every == 0:  # EMA of the weights (paper App. A)
            with torch.no_grad():
                decay = 0.0 if iteration < args.ema_start else args.ema_decay
                ema_params, params = [*ema.unet.parameters()], [*model.unet.parameters()]
                torch._foreach_lerp_(ema_params, params, 1 - decay)  # one fused call for all

        if iteration % args.log_every == 0 or iteration == args.num_iterations:
            mean_loss = loss_sum.item() / loss_count
            nan = f"diffusion loss is {mean_loss} at iteration {iteration}"
            require(math.isfinite(mean_loss), f"{nan}; lower --learning-rate or check the data")
            speed = (iteration - start_iteration) / (time.time() - start_time)
            writer.add_scalar("losses/diffusion", mean_loss, iteration)
            writer.add_scalar("charts/iterations_per_second", speed, iteration)
            eta = (args.num_iterations - iteration) / speed / 60
            print(f"iteration {iteration}/{args.num_iterations} | {speed:.1f} it/s | loss "
                  f"{mean_loss:.4f} | eta {eta:.0f} min")  # fmt: skip
            loss_sum, loss_count = torch.zeros((), device=device), 0
        if iteration % args.checkpoint_every == 0 or iteration == args.num_iterations:
            save(iteration)

    writer.close()
    print(f"wrote {checkpoint_path}")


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


if __name__ == "__main__":
    main(tyro.cli(Args))
