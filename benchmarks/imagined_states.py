"""Where Diffusion-MVE bootstraps: how far the DWM's imagined s_hat_{t+H} lie from the data, and how often it ends
an episode, against the data itself, per checkpoint, g_eval and H.

For random dataset pairs (s_t, a_t) the DWM samples one future each (the scripts' sampler, omega = 1.2, N = 3,
alpha = 0.5). In the RL scripts' normalized space (dataset mean and std, as TD3+BC and IQL see states):
- the distance of s_hat_{t+H} to the nearest dataset state of another episode, against the same distance for the
  true s_{t+H} (where the episode lasts that long): the data's own spread;
- the fraction of imagined futures that have terminated by step t+H-1, against the fraction of pairs whose
  episode really ends in a terminal within those steps;
- the mean imagined reward over the H steps against the data's.

    python benchmarks/imagined_states.py --dataset-path data/hopper-medium-local.hdf5 --checkpoints A.pt B.pt
"""

import json
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import train_dwm  # the benchmark samples with the scripts' own sampler


@dataclass
class Args:
    dataset_path: str
    """D4RL-format HDF5 file"""
    checkpoints: tuple[str, ...]
    """DWM checkpoints of that file"""
    eval_env: str = "Hopper-v4"
    """gymnasium environment of the data"""
    rtgs: tuple[float, ...] = (0.5, 0.7, 0.9)
    """g_eval values to condition on"""
    horizons: tuple[int, ...] = (1, 3, 5, 7)
    """H values"""
    pairs: int = 1024
    """dataset pairs sampled per setting"""
    seed: int = 0
    """which pairs, and the sampling noise"""
    output: str = "runs/benchmarks/imagined_states.json"
    """where the table is written as JSON"""


def nearest_distance(
    states: torch.Tensor, episodes: np.ndarray, data: torch.Tensor, data_episodes: np.ndarray
):
    """Distance of each state to the nearest dataset state that belongs to another episode."""
    distances = torch.cdist(states, data)  # (pairs, N)
    distances[torch.as_tensor(episodes[:, None] == data_episodes[None])] = float("inf")
    return distances.min(1).values


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.manual_seed(args.seed)
    dataset = train_dwm.load_dataset("x", args.dataset_path, "unused", args.eval_env)
    n = len(dataset.rewards)
    episode_of = np.repeat(
        np.arange(len(dataset.episode_ends)), np.diff(dataset.episode_ends, prepend=0)
    )
    end_of = dataset.episode_ends[episode_of]  # one past the last step of each step's episode
    observations = torch.as_tensor(dataset.observations)
    mean, std = observations.mean(0), observations.std(0) + 1e-3  # the RL scripts' normalization
    normalized = (observations - mean) / std
    pairs = np.random.default_rng(args.seed).choice(n, args.pairs, replace=False)

    rows = []
    for checkpoint in args.checkpoints:
        model = train_dwm.load_dwm_checkpoint(Path(checkpoint), dataset, torch.device("cpu"))
        for rtg in args.rtgs:
            futures = train_dwm.sample_futures(
                model,
                observations[pairs],
                torch.as_tensor(dataset.actions[pairs]),
                torch.full((len(pairs),), rtg),
                1.2,
            )
            for horizon in args.horizons:
                imagined = (futures.states[:, horizon] - mean) / std
                lasts = (
                    pairs + horizon < end_of[pairs]
                )  # the episode still runs at t+H: s_{t+H} is in the data
                true_next = normalized[pairs[lasts] + horizon]
                # a true terminal within t .. t+H-1 (the last step of an episode flagged terminal)
                ends_within = (end_of[pairs] - pairs <= horizon) & dataset.terminals[
                    end_of[pairs] - 1
                ]
                true_rewards = [
                    dataset.rewards[p : min(p + horizon, e)].mean()
                    for p, e in zip(pairs, end_of[pairs])
                ]
                row = {
                    "checkpoint": checkpoint, "iterations": torch.load(checkpoint, map_location="cpu", weights_only=True)["iteration"],
                    "prediction": model.prediction, "rtg": rtg, "horizon": horizon,
                    "imagined_distance_median": nearest_distance(imagined, episode_of[pairs], normalized, episode_of)
                    .median().item(),
                    "true_distance_median": nearest_distance(true_next, episode_of[pairs[lasts]], normalized, episode_of)
                    .median().item(),
                    "imagined_norm_max": imagined.norm(dim=1).max().item(),
                    "imagined_terminal_fraction": futures.terminals[:, horizon - 1].float().mean().item(),
                    "true_terminal_fraction": float(ends_within.mean()),
                    "imagined_reward_mean": futures.rewards[:, :horizon].mean().item(),
                    "true_reward_mean": float(np.mean(true_rewards)),
                }  # fmt: skip
                rows.append(row)
                print(f"{Path(checkpoint).parent.parent.name:>18} {row['iterations']:>6} it  g {rtg:.1f}  H {horizon}  "
                      f"distance {row['imagined_distance_median']:.2f} (data {row['true_distance_median']:.2f})  "
                      f"terminal {row['imagined_terminal_fraction']:.3f} (data {row['true_terminal_fraction']:.3f})  "
                      f"reward {row['imagined_reward_mean']:.2f} (data {row['true_reward_mean']:.2f})", flush=True)  # fmt: skip
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs"
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(
        json.dumps({"command": " ".join(sys.argv), "machine": machine, "rows": rows}, indent=2)
    )
    print(f"wrote {args.output}")
