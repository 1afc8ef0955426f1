"""The compounding-error study: per-step prediction error of the DWM, the one-step model and the Transformer on the
same held-out windows (paper App. E, "World Modeling: Prediction Error Analysis", Table E.2).

Each model is given a held-out window's s_t and its true a_t (the DWM and the Transformer also its RTG) and predicts
the window's T steps; the error per step is the MSE against the data, in dataset units. The DWM predicts the window
in one call; the one-step model and the Transformer predict step by step from their own predictions, which is where
an autoregressive model compounds its errors. The windows are those of `train_dwm.py --prediction-error`: the DWM's
held-out episodes, its T and --seed choose the same ones, so the models must hold out the DWM's episodes (train
them with the same --holdout-fraction). Beside each model checkpoint it writes `{checkpoint}.study.json`, the one-step
model's with the DWM's curves and a PNG of both; `benchmarks/report.py DIR` draws every study file under DIR.

    python train_dwm.py --env hopper-medium-v2 --holdout-fraction 0.05 --output-dir runs/held-out
    python onestep_mve.py --env hopper-medium-v2 --holdout-fraction 0.05 --output-dir runs/held-out --model-only
    python transformer_mve.py --env hopper-medium-v2 --holdout-fraction 0.05 --output-dir runs/held-out --model-only
    python benchmarks/prediction_error.py --env hopper-medium-v2 \
        --dwm-checkpoint runs/held-out/dwm/hopper-medium-v2.pt \
        --onestep-checkpoint runs/held-out/onestep/hopper-medium-v2.pt \
        --transformer-checkpoint runs/held-out/transformer/hopper-medium-v2.pt

The long-horizon study's figure (a T = 32 DWM over 31 steps, with the T = 8 DWM on the first 8 of the
same windows): `--dwm-checkpoint` the T = 32 one, `--short-dwm-checkpoint` the T = 8 one.
"""

import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import onestep_mve  # the benchmark loads and samples each model with its own script's code
import train_dwm
import transformer_mve


@dataclass
class Args:
    dwm_checkpoint: str
    """the DWM of train_dwm.py, trained with --holdout-fraction above 0: its held-out episodes and T give the windows"""
    onestep_checkpoint: str | None = None
    """the one-step model of onestep_mve.py, compared with the DWM; writes {checkpoint}.study.json and .study.png"""
    transformer_checkpoint: str | None = None
    """the Transformer of transformer_mve.py; writes {checkpoint}.study.json"""
    short_dwm_checkpoint: str | None = None
    """a DWM of a shorter T holding out the same episodes, on the first T steps of the same windows
    (beside the one-step model's study)"""
    env: str = "hopper-medium-v2"
    """D4RL dataset name, e.g. hopper-medium-v2; selects the file and the evaluation env (the scripts' --env)"""
    dataset_path: str | None = None
    """any D4RL-format HDF5 file to use instead of the D4RL download; the dataset is named after the file"""
    data_dir: str = "~/.d4rl/datasets"
    """where D4RL files are found or downloaded to (D4RL's own cache)"""
    eval_env: str | None = None
    """gymnasium environment of the data (None: from --env, i.e. Hopper-v4, Walker2d-v4 or HalfCheetah-v4)"""
    prediction_windows: int = 100
    """held-out windows per model (paper: 100 sequences per model)"""
    guidance: float = 1.2
    """DWM guidance weight omega (Decision Diffuser's 1.2)"""
    sampling_steps: int = 3
    """DWM stride-sampling steps N (the paper's value)"""
    temperature: float = 0.5
    """DWM sampling temperature (the paper's value)"""
    seed: int = 1
    """which windows (train_dwm.py --prediction-error's with the same seed) and the sampling noise"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where to sample: `auto` takes CUDA when it is available"""


# The least value of every numeric flag, checked before any work (`check_args`).
LOWER_BOUNDS = {
    "prediction_windows": 1,
    "sampling_steps": 1,
    "guidance": 0,
    "temperature": 0,
    "seed": 0,
}


def check_args(args: Args) -> None:
    """One line on stderr, before any work, for a flag that makes no sense."""
    for name, low in LOWER_BOUNDS.items():
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= low):
            sys.exit(f"error: --{name.replace('_', '-')} must be in [{low}, inf), got {value}")
    if args.onestep_checkpoint is None and args.transformer_checkpoint is None:
        sys.exit(
            "error: name a model to compare with the DWM: --onestep-checkpoint, --transformer-checkpoint or both"
        )
    for flag in ("dwm_checkpoint", "onestep_checkpoint", "transformer_checkpoint",
                 "short_dwm_checkpoint"):  # fmt: skip
        path = getattr(args, flag)
        if path is not None and not Path(path).is_file():
            sys.exit(
                f"error: --{flag.replace('_', '-')} {path} is not a file; name the checkpoint the script wrote"
            )


def choose_windows(
    windows: train_dwm.Windows, heldout_episodes: list[int], count: int, seed: int
) -> np.ndarray:
    """`count` windows lying inside held-out episodes, drawn as `train_dwm.py --prediction-error` draws them."""
    heldout = np.flatnonzero(np.isin(windows.episodes, heldout_episodes) & windows.inside)
    if len(heldout) == 0:
        sys.exit(
            "error: no window lies wholly inside a held-out episode; train with a larger --holdout-fraction"
        )
    return np.random.default_rng(seed).choice(heldout, min(count, len(heldout)), replace=False)


def mse_curves(
    states: torch.Tensor,
    rewards: torch.Tensor,
    true_states: torch.Tensor,
    true_rewards: torch.Tensor,
):
    """Per-step mean, std and median over windows of the observation and reward MSE, and each window's observation
    MSE; states (windows, T, obs_dim). The median says whether the typical window compounds as the mean does: a few
    windows can carry the mean."""
    observation_mse = ((states - true_states) ** 2).mean(-1)  # (windows, T)
    reward_mse = (rewards - true_rewards) ** 2
    return {
        "observation_mse": observation_mse.mean(0).tolist(), "observation_mse_std": observation_mse.std(0).tolist(),
        "observation_mse_median": observation_mse.quantile(0.5, dim=0).tolist(),
        "observation_mse_windows": observation_mse.tolist(),  # (windows, T): for any other statistic
        "reward_mse": reward_mse.mean(0).tolist(), "reward_mse_std": reward_mse.std(0).tolist(),
        "reward_mse_median": reward_mse.quantile(0.5, dim=0).tolist(),
    }  # fmt: skip


def onestep_against_dwm(
    dynamics, dwm, windows: train_dwm.Windows, args: Args, short_dwm=None
) -> dict:
    """Both models on the same windows: the DWM samples the window in one call from s_t, the true a_t and the
    window's RTG; the one-step model steps from its own predictions with the data's true actions. Step 1 is s_t
    (error 0) and r_t. A shorter DWM samples its own T steps from the same s_t, a_t and RTG."""
    chosen = choose_windows(
        windows, dwm.config["heldout_episodes"], args.prediction_windows, args.seed
    )
    rows = windows.starts[chosen][:, None] + np.arange(dwm.horizon)  # (windows, T)
    device = dwm.alpha_bar.device
    true_states = torch.as_tensor(windows.states[rows], device=device)
    true_rewards = torch.as_tensor(windows.rewards[rows], device=device)
    true_actions = torch.as_tensor(windows.actions[rows], device=device)
    futures = train_dwm.sample_futures(
        dwm, true_states[:, 0], true_actions[:, 0], torch.as_tensor(windows.rtg[rows[:, 0]], device=device),
        args.guidance, args.sampling_steps, args.temperature,
    )  # fmt: skip
    states, predicted_states, predicted_rewards = true_states[:, 0], [true_states[:, 0]], []
    for h in range(dwm.horizon):
        states, rewards, _ = dynamics.sample(states, true_actions[:, h])
        predicted_rewards.append(rewards)
        predicted_states.append(states)
    one_step_states = torch.stack(
        predicted_states[:-1], 1
    )  # (windows, T, obs_dim): s_t, s_hat_{t+1}, ...
    report = {"dataset": dwm.config["dataset"], "windows": len(chosen), "units": "dataset units"}
    report["window_starts"] = windows.starts[chosen].tolist()
    report["steps"] = list(range(1, dwm.horizon + 1))
    report["one_step"] = mse_curves(
        one_step_states, torch.stack(predicted_rewards, 1), true_states, true_rewards
    )
    report["dwm"] = mse_curves(futures.states, futures.rewards, true_states, true_rewards)
    if short_dwm is not None:
        short = train_dwm.sample_futures(
            short_dwm, true_states[:, 0], true_actions[:, 0],
            torch.as_tensor(windows.rtg[rows[:, 0]], device=device),
            args.guidance, args.sampling_steps, args.temperature,
        )  # fmt: skip
        length = short_dwm.horizon
        report["dwm_short"] = mse_curves(
            short.states, short.rewards, true_states[:, :length], true_rewards[:, :length]
        ) | {"T": length}
    return report


def transformer_rollouts(model, windows: train_dwm.Windows, args: Args) -> dict:
    """The Transformer rolled out T steps from each window's s_t, true a_t and RTG. Step 1 is s_t (error 0)."""
    chosen = choose_windows(
        windows, model.config["heldout_episodes"], args.prediction_windows, args.seed
    )
    names, device = ("rtg", "states", "actions", "rewards", "terminated"), model.state_mean.device
    steps = {name: torch.as_tensor(getattr(windows, name), device=device) for name in names}
    truth = transformer_mve.window_batch(steps, windows.starts[chosen], model.horizon)
    futures = transformer_mve.sample_futures(
        model, truth["states"][:, 0], truth["actions"][:, 0], truth["rtg"][:, 0], model.horizon
    )
    states = futures.states[
        :, : model.horizon
    ]  # s_t, s_hat_{t+1}, ..., s_hat_{t+T-1}: the last lies past the window
    return {
        "dataset": model.config["dataset"],
        "windows": len(chosen),
        "window_starts": windows.starts[chosen].tolist(),
        "units": "dataset units",
        "steps": list(range(1, model.horizon + 1)),
        "transformer": mse_curves(states, futures.rewards, truth["states"], truth["rewards"]),
    }


def plot_onestep_against_dwm(report: dict, path: Path) -> None:
    """Both models' per-step MSE curves, observation and reward, mean and median (dashed) on a log axis, as a PNG
    written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    for axis, key, title in zip(
        axes, ("observation_mse", "reward_mse"), ("observation MSE", "reward MSE")
    ):
        curves = [("one_step", "one-step model"), ("dwm", f"DWM, T = {len(report['steps'])}")]
        curves += (
            [("dwm_short", f"DWM, T = {report['dwm_short']['T']}")] if "dwm_short" in report else []
        )
        # step 1's observation is s_t itself: no error to draw
        first = int(key == "observation_mse")
        for name, label in curves:
            steps = report["steps"][first : len(report[name][key])]
            mean, median = report[name][key][first:], report[name][f"{key}_median"][first:]
            (line,) = axis.plot(steps, mean, marker="o", markersize=3, label=f"{label}, mean")
            axis.plot(steps, median, ls="--", color=line.get_color(), label="median")
        axis.set(xlabel="prediction step", ylabel=f"{title} (log axis)", yscale="log",
                 title=f"{title}, {report['dataset']}")  # fmt: skip
        axis.legend()
    figure.tight_layout()
    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".png")
    os.close(handle)
    figure.savefig(tmp)
    plt.close(figure)
    os.replace(tmp, path)


def refuse_other_episodes(model_name: str, model, dwm, dwm_path: Path) -> None:
    """A model that held out other episodes than the DWM's may have trained on the windows it is measured on."""
    if model.config["heldout_episodes"] != dwm.config["heldout_episodes"]:
        sys.exit(f"error: the {model_name} and the DWM {dwm_path} hold out other episodes; train both with the same "
                 "--holdout-fraction")  # fmt: skip


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    device = train_dwm.resolve_device(args.device)
    dataset = train_dwm.load_dataset(args.env, args.dataset_path, args.data_dir, args.eval_env)

    # Each study starts from --seed with its models built after it (building one draws from the generator), as if
    # it ran alone: its numbers do not depend on which other models are given.
    torch.manual_seed(args.seed)
    dwm_path = Path(args.dwm_checkpoint)
    dwm = train_dwm.load_dwm_checkpoint(dwm_path, dataset, device)
    if not dwm.config["heldout_episodes"]:
        sys.exit(
            f"error: {dwm_path} holds out no episode to study; train it with --holdout-fraction above 0"
        )
    if args.sampling_steps > len(dwm.alpha_bar) - 1:
        sys.exit(f"error: --sampling-steps must be at most the DWM's K = {len(dwm.alpha_bar) - 1}")

    if args.onestep_checkpoint:
        model_path = Path(args.onestep_checkpoint)
        dynamics = onestep_mve.load_dynamics(model_path, dataset, device)
        refuse_other_episodes("one-step model", dynamics, dwm, dwm_path)
        windows = train_dwm.build_windows(
            dataset, dwm.horizon, dwm.config["gamma"]
        )  # the DWM's RTG
        short_dwm = None
        if args.short_dwm_checkpoint:
            with torch.random.fork_rng():  # built without a draw from the study's generator
                short_dwm = train_dwm.load_dwm_checkpoint(
                    Path(args.short_dwm_checkpoint), dataset, device
                )
            refuse_other_episodes("shorter DWM", short_dwm, dwm, dwm_path)
            if short_dwm.horizon >= dwm.horizon:
                sys.exit(
                    f"error: --short-dwm-checkpoint has T = {short_dwm.horizon}, not below the DWM's {dwm.horizon}"
                )
        report = onestep_against_dwm(dynamics, dwm, windows, args, short_dwm)
        report |= {"dwm_checkpoint": str(dwm_path), "model_checkpoint": str(model_path),
                   "short_dwm_checkpoint": args.short_dwm_checkpoint}  # fmt: skip
        study_path = model_path.with_suffix(".study.json")
        train_dwm.save_atomically(report, study_path)
        plot_onestep_against_dwm(report, study_path.with_suffix(".png"))
        print(
            f"per-step MSE on {report['windows']} held-out windows of {dataset.name} (dataset units)"
        )
        print(
            f"{'step':>4} {'one-step obs':>13} {'DWM obs':>10} {'one-step reward':>16} {'DWM reward':>11}"
        )
        one_step, diffusion = report["one_step"], report["dwm"]
        for i, step in enumerate(report["steps"]):
            print(f"{step:>4} {one_step['observation_mse'][i]:>13.4f} {diffusion['observation_mse'][i]:>10.4f} "
                  f"{one_step['reward_mse'][i]:>16.6f} {diffusion['reward_mse'][i]:>11.6f}")  # fmt: skip
        print(f"wrote {study_path} and {study_path.with_suffix('.png')}")

    if args.transformer_checkpoint:
        torch.manual_seed(args.seed)
        model_path = Path(args.transformer_checkpoint)
        world_model = transformer_mve.load_world_model(model_path, dataset, device)
        refuse_other_episodes("Transformer", world_model, dwm, dwm_path)
        if world_model.horizon != dwm.horizon:
            sys.exit(f"error: the Transformer's T = {world_model.horizon} is not the DWM's T = {dwm.horizon}; train "
                     "it with the DWM's --sequence-length")  # fmt: skip
        # Decision Transformer's undiscounted return-to-go (gamma = 1), the RTG the Transformer was trained on
        windows = train_dwm.build_windows(dataset, world_model.horizon, gamma=1.0)
        report = transformer_rollouts(world_model, windows, args) | {
            "model_checkpoint": str(model_path)
        }
        study_path = model_path.with_suffix(".study.json")
        train_dwm.save_atomically(report, study_path)
        print(
            f"Transformer per-step MSE on {report['windows']} held-out windows of {dataset.name} (dataset units)"
        )
        print(f"{'step':>4} {'observation MSE':>16} {'reward MSE':>12}")
        curves = report["transformer"]
        for step, obs_mse, reward_mse in zip(
            report["steps"], curves["observation_mse"], curves["reward_mse"]
        ):
            print(f"{step:>4} {obs_mse:>16.4f} {reward_mse:>12.6f}")
        print(f"wrote {study_path}")
