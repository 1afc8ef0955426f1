"""The paper's two cost claims against other uses of diffusion, measured in one run on this machine.

1. Sampling 128 imagined futures of H steps (paper App. E, "Autoregressive Diffusion", its table of sampling
   time against H): the DWM (T = 8) samples the whole window in one sampler call, so its time does not depend on
   H; autoregressive diffusion (AD) is a one-step diffusion model, the DWM's U-Net at the same size over
   (s_t, a_t) -> (r_t, s_{t+1}), rolled out H times with the policy's actions, so its time grows with H. Both
   with N = 3 sampling steps and guidance, as the DWM scripts sample. AD's window is T = 4 by default, the
   shortest the U-Net takes (it halves the window twice); only its first transition is used.
2. Acting (paper Sec. 5, the table of DD against DWM-TD3BC): Decision Diffuser samples a T = 32 plan at every
   environment step; DWM-TD3BC's policy is one MLP call. Seconds per action and per episode, one episode at a
   time, in the real environment.

The networks are untrained unless trained ones are given (`--dd-policy`, `--td3bc-policy`): the time of a
forward pass does not depend on the weights, but an untrained policy falls early, so its episodes are short.
On a CPU the absolute times are not the paper's (an A6000); the ratios are the figures to compare.

    python benchmarks/sampling_time.py --dataset-path data/walker2d-medium-local.hdf5 --eval-env Walker2d-v4
"""

import functools
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import decision_diffuser  # the scripts' own models, sampler and evaluation are what is timed
import dwm_td3bc
import train_dwm

HORIZONS = (1, 3, 5, 7)
# The paper's numbers: seconds for 128 futures on an A6000 (App. E), and inference seconds per episode, averaged
# over its nine D4RL datasets (Sec. 5; walker2d-medium: DD 8.09, DWM-TD3BC 2.00).
PAPER_DWM_S = dict.fromkeys(HORIZONS, 0.031)
PAPER_AD_S = {1: 0.030, 3: 0.087, 5: 0.145, 7: 0.198}
PAPER_DD_EPISODE_S, PAPER_TD3BC_EPISODE_S = 7.531, 1.620


@dataclass
class Args:
    dataset_path: str = "data/walker2d-medium-local.hdf5"
    """D4RL-format HDF5 file: its sizes, normalizers and start states (the paper times walker2d-medium-v2)"""
    eval_env: str = "Walker2d-v4"
    """gymnasium environment of the data"""
    preset: Literal["paper", "small"] = "small"
    """the network of every diffusion model, train_dwm.py's preset of that name"""
    batch_size: int = 128
    """futures per sample (the paper's 128, the RL batch size)"""
    horizons: tuple[int, ...] = HORIZONS
    """H of the sampling table, each below the DWM's T = 8 (the paper's 1, 3, 5, 7)"""
    ad_sequence_length: int = 4
    """T of AD's one-step model: 4, the shortest window the U-Net takes, or 8, the DWM's own call (on a CPU the
    paper's network runs slower at T = 4 than at 8, BENCHMARKS.md)"""
    repeats: int = 20
    """timed samples per method and H, after one untimed warm-up (the paper averages 100)"""
    episodes: int = 3
    """episodes of DD and of the TD3+BC policy for the acting table"""
    dd_policy: str | None = None
    """a policy.pt of decision_diffuser.py to act with (None: an untrained DD of --preset, T = 32)"""
    td3bc_policy: str | None = None
    """a policy.pt of dwm_td3bc.py to act with (None: an untrained actor)"""
    guidance: float = 1.2
    """classifier-free guidance weight of every sampler call (as the DWM scripts)"""
    sampling_steps: int = 3
    """N of every sampler call (the paper's 3)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where the models run"""
    seed: int = 1
    """seed of the samples and the episodes"""
    output: str = "runs/benchmarks/sampling_time.json"
    """where the tables are written as JSON"""


def dwm_config(dataset: train_dwm.Dataset, preset: str, sequence_length: int) -> dict:
    """train_dwm.py's configuration of a DWM of this dataset at the preset's network and window length T."""
    dim, dim_mults, prediction, state_normalizer = train_dwm.PRESETS[preset]
    return {
        "dataset": dataset.name, "task": dataset.task, "eval_env": dataset.eval_env,
        "obs_dim": dataset.observations.shape[1], "act_dim": dataset.actions.shape[1],
        "sequence_length": sequence_length, "diffusion_steps": 5, "dim": dim, "dim_mults": list(dim_mults),
        "prediction": prediction, "state_normalizer": state_normalizer, "num_quantiles": 1001, "gamma": 0.99,
        "rtg_scale": train_dwm.TASKS[dataset.task]["rtg_scale"], "heldout_episodes": [],
    }  # fmt: skip


def make_dwm(dataset: train_dwm.Dataset, preset: str, sequence_length: int, device: torch.device):
    """An untrained DWM with the data's normalizers (T = 8: the DWM; AD's one-step model: --ad-sequence-length)."""
    model = train_dwm.DiffusionWorldModel(dwm_config(dataset, preset, sequence_length)).to(device)
    train_dwm.fit_normalizers(model, train_dwm.build_windows(dataset, sequence_length, 0.99))
    return model.eval().requires_grad_(False)


@torch.no_grad()
def autoregressive_rollout(
    model, policy, states, actions, rtg, horizon: int, guidance: float, sampling_steps: int
):
    """AD's H-step rollout: one sampler call per step, from the last imagined state and the policy's action.

    Returns r_t..r_{t+H-1}, continues and s_hat_{t+H} as DWM-TD3BC's `target_steps` does, so the same
    Diff-MVE target reads either. A sampled terminal ends the future: continues stay 0 from it on, and the
    state stays the terminal state (absorbing, as the DWM's training windows are padded).
    """
    rewards, continues = [], []
    terminated = torch.zeros(len(states), dtype=torch.bool, device=states.device)
    for h in range(horizon):
        step = train_dwm.sample_futures(model, states, actions, rtg, guidance, sampling_steps)
        rewards.append(step.rewards[:, 0])  # r_hat_{t+h}
        terminated = terminated | step.terminals[:, 0]
        continues.append(1.0 - terminated.float())
        states = torch.where(terminated[:, None], states, step.states[:, 1])  # s_hat_{t+h+1}
        if h < horizon - 1:
            actions = policy(states)
    return torch.stack(rewards, 1), torch.stack(continues, 1), states


def seconds(function, repeats: int, device: torch.device) -> list[float]:
    """Wall time of each of `repeats` calls, after one untimed warm-up call."""
    function()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        function()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return times


class TimedActor(nn.Module):
    """A policy for `evaluate` that records the seconds of each of its calls."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor, self.seconds = actor, []

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        start = time.perf_counter()
        actions = self.actor(obs)
        if actions.is_cuda:
            torch.cuda.synchronize()
        self.seconds.append(time.perf_counter() - start)
        return actions


def td3bc_episodes(
    args: Args, dataset, device: torch.device
) -> tuple[np.ndarray, list, list, list]:
    """Returns, inference seconds per episode and per action, and each episode's wall time (the environment's
    steps included) of DWM-TD3BC's policy, one episode at a time."""
    obs_dim, act_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    actor = dwm_td3bc.Actor(obs_dim, act_dim)
    observations = torch.as_tensor(dataset.observations)
    obs_mean, obs_std = observations.mean(0), observations.std(0) + 1e-3
    if args.td3bc_policy:
        policy = torch.load(args.td3bc_policy, map_location="cpu", weights_only=False)
        actor.load_state_dict(policy["actor"])
        obs_mean, obs_std = policy["obs_mean"], policy["obs_std"]
    timed = TimedActor(actor.to(device).eval())
    returns, per_episode, per_action, wall = [], [], [], []
    for episode in range(args.episodes):
        timed.seconds, start = [], time.perf_counter()
        returns.append(
            dwm_td3bc.evaluate(
                timed,
                dataset.evaluation,
                1,
                args.seed + episode,
                obs_mean.to(device),
                obs_std.to(device),
            )
        )
        wall.append(time.perf_counter() - start)
        per_episode.append(sum(timed.seconds))
        per_action += timed.seconds
    return np.concatenate(returns), per_episode, per_action, wall


def dd_episodes(args: Args, dataset, device: torch.device) -> tuple[np.ndarray, list, list, list]:
    """The same for Decision Diffuser, replanning at every step."""
    if args.dd_policy:
        model, policy = decision_diffuser.load_policy(Path(args.dd_policy), device)
        rtg = policy["rtg"]
    else:
        config = dwm_config(dataset, args.preset, 32)
        model = decision_diffuser.DecisionDiffuser(config).to(device)
        decision_diffuser.fit_normalizers(model, decision_diffuser.build_windows(dataset, 32, 0.99))
        model, rtg = model.eval().requires_grad_(False), 0.7
    settings = decision_diffuser.Args(guidance=args.guidance, sampling_steps=args.sampling_steps)
    planner = decision_diffuser.Planner(model, rtg, settings)
    returns, per_episode, per_action, wall = [], [], [], []
    for episode in range(args.episodes):
        start = time.perf_counter()
        episode_return, episode_s, action_s = decision_diffuser.evaluate_planner(
            planner, dataset.evaluation, 1, args.seed + episode
        )
        wall.append(time.perf_counter() - start)
        returns.append(episode_return)
        per_episode += episode_s
        per_action += action_s
    return np.concatenate(returns), per_episode, per_action, wall


def mean_std(values) -> dict:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


if __name__ == "__main__":
    args = tyro.cli(Args)
    if (
        any(not 1 <= h < 8 for h in args.horizons)
        or min(args.batch_size, args.repeats, args.episodes) < 1
    ):
        sys.exit(
            "error: every --horizons must be in [1, 8), and --batch-size, --repeats, --episodes at least 1"
        )
    if args.ad_sequence_length not in (4, 8):
        sys.exit("error: --ad-sequence-length must be 4 or 8 (a window the U-Net can halve twice)")
    torch.manual_seed(args.seed)
    device = train_dwm.resolve_device(args.device)
    dataset = train_dwm.load_dataset("unused", args.dataset_path, "unused", args.eval_env)
    dwm, ad_model = (
        make_dwm(dataset, args.preset, 8, device),
        make_dwm(dataset, args.preset, args.ad_sequence_length, device),
    )
    actor = (
        dwm_td3bc.Actor(dataset.observations.shape[1], dataset.actions.shape[1]).to(device).eval()
    )
    obs_mean, obs_std = dwm.state_mean, dwm.state_std
    rows = torch.as_tensor(
        np.random.default_rng(args.seed).choice(len(dataset.rewards), args.batch_size),
        device=device,
    )
    states = torch.as_tensor(dataset.observations, device=device)[rows]
    actions = torch.as_tensor(dataset.actions, device=device)[rows]
    rtg = torch.full((args.batch_size,), 0.7, device=device)
    parameters = sum(p.numel() for p in dwm.unet.parameters())
    assert parameters == sum(p.numel() for p in ad_model.unet.parameters())  # the same network size

    def ad_policy(ad_states: torch.Tensor) -> torch.Tensor:
        return actor(
            (ad_states - obs_mean) / obs_std
        )  # AD's policy sees normalized states, as TD3+BC's does

    sampling = {}
    for horizon in args.horizons:
        dwm_s = seconds(
            functools.partial(train_dwm.sample_futures, dwm, states, actions, rtg, args.guidance, args.sampling_steps),
            args.repeats, device,
        )  # fmt: skip
        ad_s = seconds(
            functools.partial(
                autoregressive_rollout, ad_model, ad_policy, states, actions, rtg, horizon, args.guidance,
                args.sampling_steps,
            ),
            args.repeats, device,
        )  # fmt: skip
        sampling[horizon] = {"dwm_s": mean_std(dwm_s), "ad_s": mean_std(ad_s)}
        print(f"H = {horizon}: DWM {np.mean(dwm_s):.4f} s, AD {np.mean(ad_s):.4f} s", flush=True)

    dd_returns, dd_episode_s, dd_action_s, dd_wall = dd_episodes(args, dataset, device)
    td3bc_returns, td3bc_episode_s, td3bc_action_s, td3bc_wall = td3bc_episodes(
        args, dataset, device
    )
    acting = {
        name: {"action_s": mean_std(action_s), "episode_s": mean_std(episode_s), "episode_wall_s": mean_std(wall),
               "episode_steps": len(action_s) / args.episodes, "returns": returns.tolist()}
        for name, returns, episode_s, action_s, wall in (
            ("dd", dd_returns, dd_episode_s, dd_action_s, dd_wall),
            ("td3bc", td3bc_returns, td3bc_episode_s, td3bc_action_s, td3bc_wall),
        )
    }  # fmt: skip

    accelerator = torch.cuda.get_device_name() if device.type == "cuda" else "no GPU"
    machine = f"{platform.machine()}, {torch.get_num_threads()} torch threads, {accelerator}, torch {torch.__version__}"
    report = {
        "machine": machine, "dataset_path": args.dataset_path, "preset": args.preset,
        "unet_parameters": parameters, "batch_size": args.batch_size, "repeats": args.repeats,
        "sampling_steps": args.sampling_steps, "dwm_sequence_length": 8, "ad_sequence_length": args.ad_sequence_length,
        "sampling": sampling, "acting": acting, "episodes": args.episodes, "dd_policy": args.dd_policy,
        "td3bc_policy": args.td3bc_policy,
        "paper": {"dwm_s": PAPER_DWM_S, "ad_s": PAPER_AD_S, "dd_episode_s": PAPER_DD_EPISODE_S,
                  "td3bc_episode_s": PAPER_TD3BC_EPISODE_S, "machine": "NVIDIA A6000"},
    }  # fmt: skip
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    train_dwm.save_atomically(report, Path(args.output))

    print(f"\nSampling {args.batch_size} futures of H steps, N = {args.sampling_steps}, {args.preset} network "
          f"({parameters / 1e6:.2f}M parameters), seconds; ours on {machine}, mean of {args.repeats}")  # fmt: skip
    print("| method | " + " | ".join(f"H = {h}" for h in args.horizons) + " |")
    print("| --- |" + " --- |" * len(args.horizons))
    lines = {
        "DWM (T = 8), paper (A6000)": [
            f"{PAPER_DWM_S[h]:.3f}" if h in PAPER_DWM_S else "-" for h in args.horizons
        ],
        "AD, paper (A6000)": [
            f"{PAPER_AD_S[h]:.3f}" if h in PAPER_AD_S else "-" for h in args.horizons
        ],
        "AD / DWM, paper": [
            f"{PAPER_AD_S[h] / PAPER_DWM_S[h]:.2f}" if h in PAPER_AD_S else "-"
            for h in args.horizons
        ],
        "DWM (T = 8), ours": [f"{sampling[h]['dwm_s']['mean']:.4f}" for h in args.horizons],
        f"AD (T = {args.ad_sequence_length}), ours": [
            f"{sampling[h]['ad_s']['mean']:.4f}" for h in args.horizons
        ],
        "AD / DWM, ours": [
            f"{sampling[h]['ad_s']['mean'] / sampling[h]['dwm_s']['mean']:.2f}"
            for h in args.horizons
        ],
    }
    for name, cells in lines.items():
        print(f"| {name} | " + " | ".join(cells) + " |")

    dd, td3bc = acting["dd"], acting["td3bc"]
    print(f"\nActing, one episode at a time, {args.episodes} episodes each (DD: {args.dd_policy or 'untrained'}, "
          f"T = 32; DWM-TD3BC's policy: {args.td3bc_policy or 'untrained'})")  # fmt: skip
    print("| | DD | DWM-TD3BC's policy | DD / policy |")
    print("| --- | --- | --- | --- |")
    print(f"| inference s per episode, paper (A6000, mean of 9 datasets) | {PAPER_DD_EPISODE_S:.3f} "
          f"| {PAPER_TD3BC_EPISODE_S:.3f} | {PAPER_DD_EPISODE_S / PAPER_TD3BC_EPISODE_S:.1f} |")  # fmt: skip
    print(f"| inference ms per action, ours | {1000 * dd['action_s']['mean']:.2f} +- {1000 * dd['action_s']['std']:.2f} "
          f"| {1000 * td3bc['action_s']['mean']:.3f} +- {1000 * td3bc['action_s']['std']:.3f} "
          f"| {dd['action_s']['mean'] / td3bc['action_s']['mean']:.0f} |")  # fmt: skip
    for label, key in (
        ("inference s per episode", "episode_s"),
        ("episode s, env steps included", "episode_wall_s"),
    ):
        print(f"| {label}, ours | {dd[key]['mean']:.2f} +- {dd[key]['std']:.2f} ({dd['episode_steps']:.0f} steps) "
              f"| {td3bc[key]['mean']:.3f} +- {td3bc[key]['std']:.3f} ({td3bc['episode_steps']:.0f} steps) "
              f"| {dd[key]['mean'] / td3bc[key]['mean']:.1f} |")  # fmt: skip
    print(f"wrote {args.output}")
