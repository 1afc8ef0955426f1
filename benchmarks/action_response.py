"""Does the DWM's imagined future respond to the action a_t as the simulator does?

Diffusion-MVE's target for Q(s_t, a_t) depends on a_t only through the future that the DWM samples from
(s_t, a_t), so the critic can rank the data's actions, and IQL's advantage-weighted policy improve on them, only
as far as the DWM's future moves with a_t. For random dataset pairs the simulator is put into the pair's recorded
state (the file's `infos/qpos` and `infos/qvel`, D4RL's keys) and stepped once with a_t and once with a perturbed
a'_t = clip(a_t + N(0, sigma^2), -1, 1); the DWM samples M futures for each of the two actions with the same
noise (the scripts' sampler: omega = 1.2, N = 3, alpha = 0.5). In the RL scripts' normalized space (dataset mean
and std), over pairs and state dimensions:
- slope: the least-squares slope (through 0) of the DWM's change of the mean s_hat_{t+1} on the simulator's change
  of s_{t+1}: 1 when the DWM moves with the action as physics does, 0 when it ignores the action;
- correlation of the two changes; and the same two numbers for r_t.
The simulator's s_{t+1} under a_t must reproduce the file's next observation (the replay error), or the file's
states are not those of its observations and the benchmark stops.

    python benchmarks/action_response.py --dataset-path data/hopper-medium-local.hdf5 --checkpoints A.pt B.pt
"""

import json
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import train_dwm  # the benchmark samples with the scripts' own sampler


@dataclass
class Args:
    dataset_path: str
    """D4RL-format HDF5 file with infos/qpos and infos/qvel (the simulator state before each step)"""
    checkpoints: tuple[str, ...]
    """DWM checkpoints of that file"""
    eval_env: str = "Hopper-v4"
    """gymnasium environment of the data"""
    rtg: float = 0.7
    """g_eval the DWM is conditioned on (the RL scripts' default for medium data)"""
    pairs: int = 256
    """dataset pairs"""
    futures: int = 8
    """M, futures sampled per pair and action, averaged"""
    action_noise: float = 0.5
    """sigma of the perturbation of a_t"""
    seed: int = 0
    """which pairs, the perturbations and the sampling noise"""
    output: str = "runs/benchmarks/action_response.json"
    """where the table is written as JSON"""


def simulate_step(
    env, qpos: np.ndarray, qvel: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Next observation and reward of one step from each recorded simulator state."""
    next_obs, rewards = [], []
    for position, velocity, action in zip(qpos, qvel, actions):
        env.set_state(position, velocity)
        observation, reward, *_ = env.step(action)
        next_obs.append(observation)
        rewards.append(reward)
    return np.array(next_obs, np.float32), np.array(rewards, np.float32)


def mean_next_step(
    model, states: np.ndarray, actions: np.ndarray, rtg: float, futures: int, seed: int
):
    """Mean s_hat_{t+1} and r_hat_t over M futures per pair; the same seed for any action (common noise)."""
    torch.manual_seed(seed)
    sampled = train_dwm.sample_futures(
        model, torch.as_tensor(states).repeat(futures, 1), torch.as_tensor(actions).repeat(futures, 1),
        torch.full((futures * len(states),), rtg), 1.2,
    )  # fmt: skip
    next_states = sampled.states[:, 1].reshape(futures, len(states), -1).mean(0).numpy()
    return next_states, sampled.rewards[:, 0].reshape(futures, len(states)).mean(0).numpy()


def slope_and_correlation(true_change: np.ndarray, model_change: np.ndarray) -> tuple[float, float]:
    """Least-squares slope through 0 of the model's change on the true one, and their correlation."""
    true_change, model_change = true_change.ravel(), model_change.ravel()
    slope = float((true_change * model_change).sum() / (true_change * true_change).sum())
    return slope, float(np.corrcoef(true_change, model_change)[0, 1])


if __name__ == "__main__":
    args = tyro.cli(Args)
    dataset = train_dwm.load_dataset("x", args.dataset_path, "unused", args.eval_env)
    with h5py.File(args.dataset_path, "r") as file:
        if "infos/qpos" not in file or "infos/qvel" not in file:
            sys.exit(
                f"error: {args.dataset_path} has no infos/qpos and infos/qvel; the benchmark replays them"
            )
        qpos, qvel = file["infos/qpos"][:], file["infos/qvel"][:]
    rng = np.random.default_rng(args.seed)
    pairs = rng.choice(len(dataset.rewards), args.pairs, replace=False)
    actions = dataset.actions[pairs]
    perturbed = np.clip(actions + rng.normal(0, args.action_noise, actions.shape), -1, 1).astype(
        np.float32
    )

    env = gym.make(args.eval_env).unwrapped
    env.reset(seed=args.seed)
    true_next, true_rewards = simulate_step(env, qpos[pairs], qvel[pairs], actions)
    perturbed_next, perturbed_rewards = simulate_step(env, qpos[pairs], qvel[pairs], perturbed)
    std = (
        dataset.observations.std(0) + 1e-3
    )  # the RL scripts' normalization (the mean cancels in changes)
    replay_error = float(np.abs((true_next - dataset.next_observations[pairs]) / std).max())
    if replay_error > 1e-2:
        sys.exit(f"error: replaying infos/qpos and infos/qvel in {args.eval_env} misses the file's next observations "
                 f"by {replay_error:.3g} std; pass the environment the data was collected in with --eval-env")  # fmt: skip
    true_change = (perturbed_next - true_next) / std

    rows = []
    for checkpoint in args.checkpoints:
        model = train_dwm.load_dwm_checkpoint(Path(checkpoint), dataset, torch.device("cpu"))
        states = dataset.observations[pairs]
        model_next, model_rewards = mean_next_step(
            model, states, actions, args.rtg, args.futures, args.seed
        )
        model_perturbed_next, model_perturbed_rewards = mean_next_step(
            model, states, perturbed, args.rtg, args.futures, args.seed
        )
        state_slope, state_correlation = slope_and_correlation(
            true_change, (model_perturbed_next - model_next) / std
        )
        reward_slope, reward_correlation = slope_and_correlation(
            perturbed_rewards - true_rewards, model_perturbed_rewards - model_rewards
        )
        row = {
            "checkpoint": checkpoint, "iterations": torch.load(checkpoint, map_location="cpu", weights_only=True)["iteration"],
            "state_slope": state_slope, "state_correlation": state_correlation,
            "reward_slope": reward_slope, "reward_correlation": reward_correlation,
            "next_state_rms_error": float(np.sqrt((((model_next - true_next) / std) ** 2).mean())),
            "true_change_rms": float(np.sqrt((true_change**2).mean())),
        }  # fmt: skip
        rows.append(row)
        print(f"{checkpoint}: {row['iterations']} iterations | s_t+1 slope {state_slope:.2f}, correlation "
              f"{state_correlation:.2f} | r_t slope {reward_slope:.2f}, correlation {reward_correlation:.2f} | "
              f"s_t+1 error {row['next_state_rms_error']:.3f} std", flush=True)  # fmt: skip
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs"
    report = {
        "command": " ".join(sys.argv),
        "machine": machine,
        "replay_error_std": replay_error,
        "rows": rows,
    }
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")
