"""Decision Diffuser (DD), the paper's diffusion-planning baseline: plan states, act by their
inverse dynamics.

A return-conditioned diffusion model of T = 32 future states s_t, ..., s_{t+T-1} given s_t, and an
inverse dynamics model a_t = f(s_t, s_hat_{t+1}); at every environment step DD samples a whole plan
and takes its first action (Ajay et al. 2023, configured as in the paper's App. D, "MF algorithms",
the model-free ones; compared in Sec. 5 with DWM-TD3BC, whose Diffusion World Model (DWM) has the
same network and sampler). It needs the diffusion model at inference time, which is the cost the
paper measures.

    python decision_diffuser.py --env walker2d-medium-v2
    python decision_diffuser.py --dataset-path data/walker2d-medium-local.hdf5 --preset small

Paper: Ding, Zhang, Tian, Zheng (2024), https://arxiv.org/abs/2402.03570 (cited as "paper").
Reading map, in the order the code runs: `Args`; `DecisionDiffuser` (the DWM's `TemporalUnet`
over state sequences, sampled by the DWM's own `denoise`) and `Planner`, which replans at every
step (`# ALGO LOGIC`); `main`, the training loop; then the copied blocks, the same in every script:
data (episodes also split at seams, as the original implicit Q-learning (IQL) code does),
the DWM's U-Net and sampler, utilities, the training windows, evaluation, resume."""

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
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    # --- experiment ---
    exp_name: str = "decision_diffuser"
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
    """root folder of run directories"""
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
    # --- the diffusion model (paper App. D, "MF algorithms"; the rest as train_dwm.py, App. A) ---
    sequence_length: int = 32
    """T, length of the planned state sequence (the paper's DD value)"""
    diffusion_steps: int = 5
    """K, diffusion steps of training (the paper's DD value)"""
    preset: Literal["paper", "small"] = "paper"
    """train_dwm.py's preset of that name: the U-Net, its prediction target, the state normalizer"""
    p_uncond: float = 0.25
    """probability of the null return condition in training, for classifier-free guidance"""
    gamma: float = 0.99
    """discount of the return-to-go (RTG; as the DWM)"""
    batch_size: int = 64
    """windows per training batch (as the DWM)"""
    learning_rate: float = 1e-4
    """Adam learning rate of the U-Net and the inverse dynamics model (as the DWM)"""
    num_iterations: int = 2_000_000
    """training iterations of the diffusion and the inverse dynamics models, together (paper)"""
    ema_every: int = 10
    """iterations between updates of the exponential moving average (EMA) weights (as the DWM)"""
    ema_decay: float = 0.995
    """EMA decay (as the DWM)"""
    ema_start: int = 2_000
    """the EMA copies the weights until this iteration (Decision Diffuser's step_start_ema)"""
    # --- acting: a plan at every step (paper App. D) ---
    rtg: float | None = None
    """g_eval, the return of the plans (None: the DWM scripts' default; the paper searches it)"""
    guidance: float = 1.2
    """classifier-free guidance weight omega (Decision Diffuser's 1.2)"""
    sampling_steps: int = 3
    """N, stride-sampling steps of each plan (the paper's value for DD, as for the DWM)"""
    temperature: float = 0.5
    """noise temperature alpha of sampling (as the DWM)"""
    # --- evaluation and logging ---
    eval_every: int = 200_000
    """evaluate the planner every this many iterations"""
    eval_episodes: int = 10
    """episodes per evaluation (the paper's value)"""
    log_every: int = 1_000
    """print progress and log scalars every this many iterations"""


# The range of every numeric flag, checked before any work (`check_args`).
ARG_INTERVALS = {
    "sequence_length": "[2, inf)", "diffusion_steps": "[1, inf)", "p_uncond": "[0, 1]",
    "gamma": "[0, 1]", "batch_size": "[1, inf)", "learning_rate": "(0, inf)",
    "num_iterations": "[1, inf)", "ema_every": "[1, inf)", "ema_decay": "[0, 1]",
    "ema_start": "[0, inf)", "rtg": "(-inf, inf)", "guidance": "[0, inf)",
    "sampling_steps": "[1, inf)", "temperature": "[0, inf)", "eval_every": "[1, inf)",
    "eval_episodes": "[1, inf)", "log_every": "[1, inf)",
}  # fmt: skip


# ALGO LOGIC: Decision Diffuser (paper App. D, "MF algorithms"); the copied blocks after `main` are
# the infrastructure.

# U-Net dim and multipliers, prediction target and state normalizer: train_dwm.py's presets, so
# that DD and the DWM it is compared with have the same network (the paper gives DD no other).
PRESETS = {"paper": (128, (1, 4, 8), "epsilon", "cdf"), "small": (32, (1, 2, 4), "x0", "gaussian")}
# g_eval by default, as the DWM scripts take it, per task (others, medium-expert): the middle of
# the paper's searched range (App. D); for the mazes, 0.3 (docs/decisions.md, "The mazes").
DEFAULT_RTG = {"hopper": (0.7, 0.8), "walker2d": (0.7, 0.9), "halfcheetah": (0.5, 0.7)}


class DecisionDiffuser(nn.Module):
    """p(s_{t+1}, ..., s_{t+T-1} | s_t, g): the DWM's U-Net over states alone; the inverse dynamics.
    A plan x is (batch, T, obs_dim) in the model's space (states mapped to [-1, 1] by their
    cumulative distribution function (CDF) or standardized, as the DWM's); s_t is inpainted at every
    denoising step (Decision Diffuser's conditioning). `unet`, `alpha_bar`, `inpaint` and
    `estimate_x0` are what the DWM's sampler (`denoise`) uses: the same code samples both models."""

    def __init__(self, config: dict):
        super().__init__()
        self.config, obs_dim, act_dim = config, config["obs_dim"], config["act_dim"]
        self.obs_dim, self.act_dim, self.horizon = obs_dim, act_dim, config["sequence_length"]
        self.prediction, self.state_normalizer = config["prediction"], config["state_normalizer"]
        self.unet = TemporalUnet(obs_dim, 1, config["dim"], tuple(config["dim_mults"]))
        self.register_buffer("alpha_bar", cosine_schedule(config["diffusion_steps"]).float())
        known = torch.zeros(self.horizon, obs_dim, dtype=torch.bool)
        known[0] = True  # s_t, the only given entry; the loss's by index (a mask would sync)
        self.register_buffer("known", known)
        self.register_buffer("unknown", (~known).flatten().nonzero()[:, 0], persistent=False)
        levels = torch.linspace(-1, 1, config["num_quantiles"]).expand(obs_dim, -1).contiguous()
        self.register_buffer("state_quantiles", torch.zeros_like(levels))
        self.register_buffer("quantile_levels", levels)
        self.register_buffer("state_mean", torch.zeros(obs_dim))
        self.register_buffer("state_std", torch.ones(obs_dim))
        self.register_buffer("x0_low", -torch.ones(obs_dim))  # x0 estimates are clipped to these
        self.register_buffer("x0_high", torch.ones(obs_dim))
        hidden, dropout = 1024, 0.1  # the inverse dynamics (paper App. D: 3 layers, ReLU)
        self.inverse_dynamics = nn.Sequential(  # a_t = f(s_t, s_{t+1}), both in the model's space
            nn.Linear(2 * obs_dim, hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, act_dim),
        )  # fmt: skip

    # The DWM's state normalizer, inpainting and x0 estimate, on buffers of the same names.
    def normalize_states(self, states: torch.Tensor) -> torch.Tensor:
        return DiffusionWorldModel.normalize_states(self, states)

    def inpaint(self, x: torch.Tensor, known_values: torch.Tensor) -> torch.Tensor:
        return DiffusionWorldModel.inpaint(self, x, known_values)

    def estimate_x0(self, x_k, output, alpha_bar) -> torch.Tensor:
        return DiffusionWorldModel.estimate_x0(self, x_k, output, alpha_bar)

    def known_values(self, normalized_states: torch.Tensor) -> torch.Tensor:
        """(batch, T, obs_dim): s_t at step 0, zeros elsewhere (`known` keeps only step 0)."""
        values = normalized_states.new_zeros(len(normalized_states), self.horizon, self.obs_dim)
        values[:, 0] = normalized_states
        return values

    def null_action(self, batch: int) -> torch.Tensor:
        """The U-Net's action input: one constant zero per plan (DD is not action-conditioned)."""
        return self.alpha_bar.new_zeros(batch, 1)

    def act(self, states, rtg: float, guidance: float, sampling_steps: int, temperature: float):
        """Plan s_t..s_{t+T-1} from s_t (dataset units, (batch, obs_dim)); a_t = f(s_t, s_{t+1})."""
        normalized = self.normalize_states(states)
        rtg_batch = torch.full((len(states),), rtg, device=states.device)
        known, null_action = self.known_values(normalized), self.null_action(len(states))
        plan = denoise(self, known, null_action, rtg_batch, guidance, sampling_steps, temperature)
        return self.inverse_dynamics(torch.cat([normalized, plan[:, 1]], dim=-1)).clamp(-1, 1)


def fit_normalizers(model: DecisionDiffuser, windows: Windows) -> torch.Tensor:
    """Quantiles and mean / std of the data's real states (not the absorbing padding), and the
    training states' range in the model's space; returns the state table there, (rows, obs_dim)."""
    states = windows.states[windows.real]
    levels = np.linspace(0, 1, model.state_quantiles.shape[1])
    model.state_quantiles.copy_(torch.as_tensor(np.quantile(states, levels, axis=0).T))
    model.state_mean.copy_(torch.as_tensor(states.mean(0)))
    model.state_std.copy_(torch.as_tensor(states.std(0) + 1e-3))
    rows = model.normalize_states(torch.as_tensor(windows.states, device=model.state_mean.device))
    model.x0_low.copy_(rows.min(0).values)
    model.x0_high.copy_(rows.max(0).values)
    return rows


def diffusion_loss(model: DecisionDiffuser, x0, rtg, p_uncond: float) -> torch.Tensor:
    """Denoising loss with classifier-free guidance, s_t inpainted as sampling does (App. A)."""
    batch = len(x0)
    k = torch.randint(1, len(model.alpha_bar), (batch,), device=x0.device)  # k uniform in 1..K
    alpha_bar = model.alpha_bar[k][:, None, None]
    noise = torch.randn_like(x0)
    x_k = alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise
    x_k = model.inpaint(x_k, model.known_values(x0[:, 0]))
    use_rtg = (torch.rand(batch, 1, device=x0.device) >= p_uncond).float()  # b ~ Bernoulli(p)
    output = model.unet(x_k, k, rtg[:, None], model.null_action(batch), use_rtg)
    target = noise if model.prediction == "epsilon" else x0  # what the U-Net learns to output
    return ((output - target) ** 2).flatten(1)[:, model.unknown].mean()


def inverse_dynamics_loss(model: DecisionDiffuser, states, actions) -> torch.Tensor:
    """Mean squared error of a_t = f(s_t, s_{t+1}) on each window's first pair, the pair DD asks
    it about. states (batch, T, obs_dim) in the model's space, actions (batch, T, act_dim). A window
    starts at a real step, so its first pair is a transition of the data (after a terminal s_{t+1}
    is the terminal state itself). Decision Diffuser fits every pair of the window; one pair costs
    about a tenth of the time on a CPU (docs/decisions.md, "Decision Diffuser")."""
    predicted = model.inverse_dynamics(torch.cat([states[:, 0], states[:, 1]], dim=-1))
    return F.mse_loss(predicted, actions[:, 0])


class Planner(nn.Module):
    """The acting policy for `evaluate`: a fresh plan at every environment step (paper Sec. 5), its
    time recorded. `evaluate` gives it observations in dataset units; DD normalizes them itself."""

    def __init__(self, model: DecisionDiffuser, rtg: float, args: Args):
        super().__init__()
        self.model, self.rtg, self.args = model, rtg, args
        self.seconds: list[float] = []  # one per action (one plan for the batch of observations)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        start, args = time.perf_counter(), self.args
        actions = self.model.act(obs, self.rtg, args.guidance, args.sampling_steps,
                                 args.temperature)  # fmt: skip
        if actions.is_cuda:
            torch.cuda.synchronize()
        self.seconds.append(time.perf_counter() - start)
        return actions


def load_policy(path: Path, device: torch.device) -> tuple[DecisionDiffuser, dict]:
    """The EMA model and the run's settings from a policy.pt that this script wrote."""
    policy = torch.load(path, map_location=device, weights_only=True)
    model = DecisionDiffuser(policy["config"]).to(device)
    model.load_state_dict(policy["model"])
    return model.eval().requires_grad_(False), policy


def evaluate_planner(planner: Planner, spec: dict, episodes: int, seed: int):
    """Returns, inference seconds per episode and per action, one episode at a time (as an agent).
    Episode i is `evaluate`'s episode i (reset with seed + i); alone, each plan is one sample, as in
    the paper's inference-time measurement, not one batched over the evaluation's episodes."""
    zero, one = (torch.full_like(planner.model.state_mean, value) for value in (0.0, 1.0))
    returns, per_episode, per_action = [], [], []
    for episode in range(episodes):
        planner.seconds = []
        returns.append(evaluate(planner, spec, 1, seed + episode, zero, one)[0])
        per_episode.append(sum(planner.seconds))
        per_action += planner.seconds
    return np.array(returns), per_episode, per_action


def main(args: Args) -> None:
    """Decision Diffuser: the diffusion planner trained, then evaluated."""
    check_args(args, ARG_INTERVALS)
    halvings = 2 ** (len(PRESETS[args.preset][1]) - 1)  # the U-Net halves the window this often
    not_multiple = f"--sequence-length must be a multiple of {halvings} for the {args.preset} U-Net"
    require(args.sequence_length % halvings == 0, not_multiple)
    steps = args.sampling_steps <= args.diffusion_steps
    require(steps, f"--sampling-steps {args.sampling_steps} must be at most --diffusion-steps")
    device = resolve_device(args.device)
    for seed_rng in (random.seed, np.random.seed, torch.manual_seed):
        seed_rng(args.seed)

    dataset = load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)
    require(dataset.eval_env != "", NO_ANTMAZE_ENV)  # before training: the runs evaluate
    default_rtg = DEFAULT_RTG.get(dataset.task, (0.3, 0.3))[int("medium-expert" in dataset.name)]
    rtg = args.rtg if args.rtg is not None else default_rtg
    windows = build_windows(dataset, args.sequence_length, args.gamma)
    require(len(windows.starts) > 0, f"{dataset.name} has no window of {args.sequence_length} "
            "steps to train on (an episode cut by a timeout must be at least T long); lower "
            "--sequence-length")  # fmt: skip
    dim, dim_mults, prediction, state_normalizer = PRESETS[args.preset]
    config = {"dataset": dataset.name, "task": dataset.task, "eval_env": dataset.eval_env,
              "obs_dim": dataset.observations.shape[1], "act_dim": dataset.actions.shape[1],
              "sequence_length": args.sequence_length, "diffusion_steps": args.diffusion_steps,
              "dim": dim, "dim_mults": list(dim_mults), "prediction": prediction,
              "state_normalizer": state_normalizer, "num_quantiles": 1001, "gamma": args.gamma,
              "rtg_scale": TASKS[dataset.task]["rtg_scale"]}  # fmt: skip
    model = DecisionDiffuser(config).to(device)
    state_rows = fit_normalizers(model, windows)
    ema = copy.deepcopy(model).requires_grad_(False).eval()  # eval: plans without dropout
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate)
    columns = (windows.actions, windows.rtg, windows.starts)
    action_rows, rtg_rows, starts = (torch.as_tensor(column, device=device) for column in columns)
    offsets = torch.arange(args.sequence_length, device=device)
    planner = Planner(ema, rtg, args)

    parts = {"model": model, "ema": ema, "optimizer": optimizer}
    run_dir, state = start_run(args, f"{dataset.name}__{args.exp_name}__{args.seed}", parts, device)
    if args.track:  # wandb mirrors the tensorboard scalars (CleanRL)
        import wandb

        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=vars(args),
                   sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=state["iterations_done"] + 1)  # no step twice
    table = "\n".join(f"|{name}|{given}|" for name, given in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    size = sum(p.numel() for p in model.unet.parameters()) / 1e6
    print(f"DD on {dataset.name}: {len(starts)} windows of T = {args.sequence_length}, {size:.2f}M "
          f"U-Net parameters ({args.preset} preset), g_eval = {rtg}, device {device}")  # fmt: skip

    evaluations, train_time, tick = state["evaluations"], state["train_time"], time.time()
    start_time = time.time() - state["wall_time_s"]  # a resumed run's clocks go on
    loss_sums, loss_count = torch.zeros(2, device=device), 0
    # One iteration: a batch of length-T windows of states; the denoiser's loss given each window's
    # RTG (dropped with --p-uncond, for classifier-free guidance) and the inverse dynamics' loss on
    # (s_t, s_{t+1}) -> a_t, one Adam step for both, the EMA copy after. No temporal-difference
    # target: DD acts by planning states given g_eval (a discounted return-to-go divided by the
    # task's RTG scale: hopper's 0.7 is 280) and the inverse dynamics' actions between them.
    for iteration in range(state["iterations_done"] + 1, args.num_iterations + 1):
        # ALGO LOGIC: a batch of length-T windows of the data, states in the model's space
        batch = starts[torch.randint(len(starts), (args.batch_size,), device=device)]
        rows = batch[:, None] + offsets
        states = state_rows[rows]  # (batch, T, obs_dim)
        # "diffusion loss on the state sequence, conditioned on s_t and the RTG g_t" (g_t or null)
        state_loss = diffusion_loss(model, states, rtg_rows[rows[:, 0]], args.p_uncond)
        # "inverse dynamics loss on (s_t, s_{t+1}) -> a_t", trained with it in the same step
        action_loss = inverse_dynamics_loss(model, states, action_rows[rows])
        optimizer.zero_grad(set_to_none=True)
        (state_loss + action_loss).backward()
        optimizer.step()
        loss_sums += torch.stack([state_loss.detach(), action_loss.detach()])
        loss_count += 1

        if iteration % args.ema_every == 0:  # EMA of the weights, as the DWM (paper App. A)
            with torch.no_grad():  # one fused call for every parameter (torch's foreach kernels)
                decay = 0.0 if iteration < args.ema_start else args.ema_decay
                torch._foreach_lerp_([*ema.parameters()], [*model.parameters()], 1 - decay)

        if iteration % args.log_every == 0 or iteration == args.num_iterations:
            diffusion, inverse = (loss_sums / loss_count).tolist()
            for name, number in (("diffusion", diffusion), ("inverse dynamics", inverse)):
                nan = f"the {name} loss is {number} at iteration {iteration}"
                require(math.isfinite(number), f"{nan}; lower --learning-rate")
            speed = iteration / (train_time + time.time() - tick)
            writer.add_scalar("losses/diffusion", diffusion, iteration)
            writer.add_scalar("losses/inverse_dynamics", inverse, iteration)
            writer.add_scalar("charts/iterations_per_second", speed, iteration)
            score = f" | last score {evaluations[-1]['normalized_mean']:.1f}" if evaluations else ""
            eta = (args.num_iterations - iteration) / speed / 60
            print(f"iteration {iteration}/{args.num_iterations} | {speed:.1f} it/s | diffusion "
                  f"{diffusion:.4f} | inverse dynamics {inverse:.4f}{score} | eta {eta:.0f} "
                  "min")  # fmt: skip
            loss_sums, loss_count = torch.zeros(2, device=device), 0

        if iteration % args.eval_every == 0 or iteration == args.num_iterations:
            train_time += time.time() - tick
            # ALGO LOGIC: act by replanning at every step, a_t = f(s_t, s_hat_{t+1}) of a fresh plan
            played = evaluate_planner(planner, dataset.evaluation, args.eval_episodes, args.seed)
            returns, per_episode, per_action = played
            scores = np.array([normalized_score(dataset.evaluation, r) for r in returns])
            inference = {f"inference_s_per_{unit}_{stat}": float(statistic(seconds))
                         for unit, seconds in (("episode", per_episode), ("action", per_action))
                         for stat, statistic in (("mean", np.mean), ("std", np.std))}  # fmt: skip
            evaluations.append({
                "iteration": iteration, "return_mean": float(returns.mean()),
                "return_std": float(returns.std()), "normalized_mean": float(scores.mean()),
                "normalized_std": float(scores.std()), **inference,
            })  # fmt: skip
            writer.add_scalar("charts/return", returns.mean(), iteration)
            writer.add_scalar("charts/normalized_score", scores.mean(), iteration)
            writer.add_scalar("charts/inference_s_per_action", np.mean(per_action), iteration)
            print(f"evaluation at {iteration}: return {returns.mean():.1f} +- {returns.std():.1f}, "
                  f"normalized score {scores.mean():.1f} (D4RL 0-100); inference "
                  f"{np.mean(per_episode):.2f} s per episode, {1000 * np.mean(per_action):.1f} ms "
                  "per action")  # fmt: skip
            # The model and results.json after every evaluation: an interrupted run keeps them.
            policy = {"config": config, "model": ema.state_dict(), "rtg": rtg,
                      "iteration": iteration, "evaluation": dataset.evaluation}  # fmt: skip
            save_atomically(policy, run_dir / "policy.pt")
            results = {"algorithm": "DD", "dataset": dataset.name, "evaluation": dataset.evaluation,
                       "config": vars(args) | {"rtg": rtg}, "iterations_done": iteration,
                       "evaluations": evaluations, "iterations_per_second": iteration / train_time,
                       "cpu_time_s": state["cpu_time_s"] + time.process_time(),  # all sittings' CPU
                       "wall_time_s": time.time() - start_time, **inference}  # fmt: skip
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
