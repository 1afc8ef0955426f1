"""Why DWM-TD3BC rises then falls on the mazes: the explanations of BENCHMARKS.md, one at a time.

Three measurements on one local maze, each appended to `--record`:
- `imagined`: does conditioning on g_eval make the DWM imagine goals? The DWM's reward rate over
  the H steps of Diff-MVE against the data's own rate over the same steps, for dataset pairs binned
  by their distance to the rewarded point, at several g_eval (the same pairs, the same noise), and
  the shipped rollout cache's (the futures that the long table's runs learn from).
- `variants`: DWM-TD3BC at 20,000 RL iterations, seeds 1-3, changed in one setting each: H = 1
  (less imagination), more and less behaviour cloning (--alpha 1, 10; 0 is BC alone), one cached
  future per pair (M = 1), and a lower g_eval; and their base, H = 7, alpha 2.5, M = 4, g_eval
  0.3, whose runs are the long table's up to 20,000 iterations (the same command, seed and draws:
  TD3+BC has no schedule).
- `values`: the critic's Q(s, pi(s)) at dataset states against the policy's own discounted return
  from them (the point mass put there), at DWM-TD3BC's peak (5,000 iterations) and after its fall
  (20,000), and TD3+BC's at the same points, seeds 1-2.

    python benchmarks/maze_fall.py --part imagined
    python benchmarks/maze_fall.py --part variants
    python benchmarks/maze_fall.py --part values
"""

import itertools
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import dwm_td3bc
from dwm_td3bc import (  # the script's own loader, sampler and evaluation env
    load_dataset,
    load_dwm_checkpoint,
    make_eval_envs,
    sample_futures,
    save_atomically,
)

VARIANTS = {
    "H = 1": ("--horizon", "1"),
    "alpha = 1 (more BC)": ("--horizon", "7", "--alpha", "1.0"),
    "alpha = 10 (less BC)": ("--horizon", "7", "--alpha", "10.0"),
    "alpha = 0 (BC alone)": ("--horizon", "7", "--alpha", "0.0"),
    "base": ("--horizon", "7"),  # the long table's first 20,000 iterations: the same draws
    "M = 1": ("--horizon", "7", "--futures-per-pair", "1"),
    "g_eval = 0.1": ("--horizon", "7", "--rtg", "0.1"),
}
BINS = (0.0, 0.45, 1.0, 2.0, 3.0, np.inf)  # distance of s_t to the rewarded point


@dataclass
class Args:
    part: Literal["imagined", "variants", "values"] = "imagined"
    """which measurement"""
    maze: str = "umaze"
    """the local maze (maze2d-{maze}-local)"""
    horizon: int = 7
    """H of Diff-MVE (the long table's)"""
    rtgs: tuple[float, ...] = (0.0, 0.1, 0.3, 0.6)
    """g_eval of `imagined` (0.3 is the scripts' maze default)"""
    pairs: int = 4_000
    """dataset pairs of `imagined`"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of `variants`"""
    num_iterations: int = 20_000
    """RL iterations of `variants`"""
    output_dir: str = "runs/maze_long"
    """the runs and the rollout caches (the long table's, shared)"""
    record: str = "docs/maze2d/fall.json"
    """the records"""


def rates_by_distance(rewards: np.ndarray, distance: np.ndarray) -> list:
    """Per distance bin: its pair count, the mean reward per step and the share of steps paid over
    0.5 (a goal imagined, not the model's noise around 0)."""
    out = []
    for low, high in itertools.pairwise(BINS):
        inside = (distance >= low) & (distance < high)
        chosen = rewards[inside]
        rate = float(chosen.mean()) if inside.any() else None
        paid = float((chosen > 0.5).mean()) if inside.any() else None
        out.append({"distance": [low, high], "pairs": int(inside.sum()), "reward_rate": rate,
                    "paid_share": paid})  # fmt: skip
    return out


def imagined(args: Args, data_path: str) -> dict:
    dataset = load_dataset(None, data_path, "~/.d4rl/datasets", None)
    checkpoint = Path(data_path).with_suffix(".dwm.pt")
    model = load_dwm_checkpoint(checkpoint, dataset, torch.device("cpu"))
    goal = make_eval_envs(dataset.evaluation, 1).envs[0].goal  # FixedGoal's rewarded point
    ends = np.repeat(dataset.episode_ends, np.diff(dataset.episode_ends, prepend=0))
    fits = np.flatnonzero(np.arange(len(ends)) + args.horizon <= ends)  # H data steps in episode
    pairs = np.sort(np.random.default_rng(0).choice(fits, args.pairs, replace=False))
    steps = pairs[:, None] + np.arange(args.horizon)
    distance = np.linalg.norm(dataset.observations[pairs, :2] - goal, axis=1)
    record = {"maze": dataset.name, "H": args.horizon, "pairs": args.pairs, "goal": goal.tolist(),
              "data": rates_by_distance(dataset.rewards[steps], distance), "dwm": {}}  # fmt: skip
    states, actions = (torch.as_tensor(x[pairs]) for x in (dataset.observations, dataset.actions))
    for rtg in args.rtgs:
        torch.manual_seed(0)  # the same noise at every g_eval
        futures = sample_futures(model, states, actions, torch.full((len(pairs),), rtg), 1.2)
        rewards = futures.rewards[:, : args.horizon].numpy()
        record["dwm"][f"g_eval {rtg}"] = rates_by_distance(rewards, distance)
        print(f"g_eval {rtg}: {record['dwm'][f'g_eval {rtg}']}")
    for cache in (Path(args.output_dir) / "rollout_cache").glob(f"{checkpoint.stem}-*.pt"):
        saved = torch.load(cache, map_location="cpu", weights_only=True)
        rewards = torch.cat([chunk[1] for chunk in saved["chunks"]])  # (N M, T), pair by pair
        rewards = rewards.unflatten(0, (-1, saved["key"]["M"]))[pairs, :, : args.horizon]
        rewards = rewards.flatten(1).numpy()  # M futures
        record["dwm"][f"cache {saved['key']}"] = rates_by_distance(rewards, distance)
    # How long the data stays once it is paid: the controller lingers, then leaves for its next
    # goal. The discounted return from each paid row along the stream (the local build's rows are
    # one continuous walk), against a parked policy's 1 / (1 - gamma) = 100.
    paid = (np.linalg.norm(dataset.observations[:, :2] - goal, axis=1) <= 0.45).astype(float)
    rows = np.flatnonzero(paid)[np.flatnonzero(paid) + 600 < len(paid)]
    dwell = np.array([paid[i : i + 600] @ 0.99 ** np.arange(600) for i in rows])
    record["data_return_from_paid_rows"] = {"mean": float(dwell.mean()), "rows": len(rows)}
    print(f"data: {record['data']}; its return from paid rows {dwell.mean():.1f}")
    return record


def train(args: Args, data_path: str, flags: tuple, seed: int, iterations: int, name: str):
    """One dwm_td3bc.py run under the long table's --output-dir: its run folder and a record."""
    dwm = () if "none" in flags else ("--checkpoint", str(Path(data_path).with_suffix(".dwm.pt")))
    command = [sys.executable, "dwm_td3bc.py", "--dataset-path", data_path, *dwm, *flags,
               "--seed", str(seed), "--num-iterations", str(iterations), "--eval-every",
               str(min(iterations, 5000)), "--exp-name", name,
               "--output-dir", args.output_dir]  # fmt: skip
    start = time.time()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False,
                          env=os.environ | {"OMP_NUM_THREADS": "1"})  # fmt: skip
    if done.returncode != 0:
        sys.exit(f"error: {' '.join(command[1:])} failed: {done.stdout[-300:]}{done.stderr[-300:]}")
    results_path = Path(done.stdout.rsplit("wrote ", 1)[1].strip())
    results = json.loads(results_path.read_text())
    return results_path.parent, {
        "seed": seed, "command": " ".join(command[1:]),
        "iterations": [e["iteration"] for e in results["evaluations"]],
        "scores": [round(e["normalized_mean"], 2) for e in results["evaluations"]],
        "raw_targets": [round(e["mean_raw_target"], 2) for e in results["evaluations"]],
        "warned_at": results["warned_at"], "diverged": results["diverged"],
        "rollout_cache": results["rollout_cache"], "wall_time_s": round(time.time() - start),
    }  # fmt: skip


def recorded(args: Args, part: str) -> list:
    saved = json.loads(Path(args.record).read_text()) if Path(args.record).exists() else {}
    return saved.get(f"{part} {args.maze}", [])


def variant_runs(args: Args, data_path: str, save) -> list:
    """The runs in turn, each saved as it ends (`save(records)`); a run already recorded is kept."""
    records = [r for r in recorded(args, "variants") if r["iterations"][-1] == args.num_iterations]
    for (name, flags), seed in ((v, s) for v in VARIANTS.items() for s in args.seeds):
        if any((r["variant"], r["seed"]) == (name, seed) for r in records):
            continue
        cache = () if "--futures-per-pair" in flags else ("--futures-per-pair", "4")
        _, record = train(args, data_path, (*flags, *cache), seed, args.num_iterations, "fall")
        records.append({"variant": name} | record)
        save(records)
        print(f"{name} seed {seed}: {records[-1]['scores']}", flush=True)
    return records


def normalized(obs: np.ndarray, policy: dict) -> torch.Tensor:
    """Observations as the run saw them."""
    return (torch.as_tensor(obs, dtype=torch.float32) - policy["obs_mean"]) / policy["obs_std"]


def value_runs(args: Args, data_path: str, save) -> list:
    """Q(s, pi(s)) of the critic against the policy's discounted return from s, at the DWM-TD3BC
    peak (5,000 iterations) and after its fall (20,000), and TD3+BC's at the same points: for
    `pairs` // 20 dataset states, the point mass is put at s and the deterministic policy runs the
    eval env's 300 steps (gamma^300 = 0.05: the tail it cuts is at most 5% of the range)."""
    dataset = load_dataset(None, data_path, "~/.d4rl/datasets", None)
    count = args.pairs // 20
    chosen = np.random.default_rng(0).choice(len(dataset.observations), count, replace=False)
    starts = dataset.observations[chosen]
    records = recorded(args, "values")
    methods = {"DWM-TD3BC": ("--horizon", "7", "--futures-per-pair", "4"),
               "TD3+BC": ("--world-model", "none")}  # fmt: skip
    for (method, flags), seed, iterations in itertools.product(methods.items(), args.seeds[:2],
                                                               (5000, 20000)):  # fmt: skip
        if any((r["method"], r["seed"], r["iterations"][-1]) == (method, seed, iterations)
               for r in records):  # fmt: skip
            continue
        run_dir, record = train(args, data_path, flags, seed, iterations, "values")
        policy = torch.load(run_dir / "policy.pt", map_location="cpu", weights_only=True)
        obs_dim, act_dim = starts.shape[1], policy["act_dim"]
        actor, critic = dwm_td3bc.Actor(obs_dim, act_dim), dwm_td3bc.Critic(obs_dim, act_dim)
        actor.load_state_dict(policy["actor"])
        critic.load_state_dict(policy["critic"])
        envs = make_eval_envs(dataset.evaluation, count)
        obs, _ = envs.reset(seed=0)
        for env, start in zip(envs.envs, starts):  # the point mass at s: [x, y] and [vx, vy]
            env.unwrapped.point_env.set_state(
                start[:2].astype(np.float64), start[2:].astype(np.float64)
            )

        obs, discount, returns, done = starts, 1.0, np.zeros(count), np.zeros(count, dtype=bool)
        with torch.no_grad():
            q = torch.min(
                *critic(normalized(starts, policy), actor(normalized(starts, policy)))
            ).numpy()
            while not done.all():
                obs, rewards, terminated, truncated, _ = envs.step(
                    actor(normalized(obs, policy)).numpy()
                )
                returns += np.where(done, 0.0, discount * rewards)
                discount *= 0.99
                done |= terminated | truncated
        envs.close()
        goal = envs.envs[0].goal
        distance = np.linalg.norm(starts[:, :2] - goal, axis=1)
        by_distance = []
        for low, high in itertools.pairwise(BINS):
            inside = (distance >= low) & (distance < high)
            if inside.any():
                by_distance.append({"distance": [low, high], "states": int(inside.sum()),
                                    "q": float(q[inside].mean()),
                                    "monte_carlo": float(returns[inside].mean())})  # fmt: skip
        records.append({"method": method} | record | {
            "states": count, "q_mean": float(q.mean()), "monte_carlo_mean": float(returns.mean()),
            "correlation": float(np.corrcoef(q, returns)[0, 1]),
            "by_distance": by_distance})  # fmt: skip
        save(records)
        print(f"{method} seed {seed} at {iterations}: score {record['scores'][-1]}, Q "
              f"{q.mean():.1f} against the return {returns.mean():.1f}", flush=True)  # fmt: skip
    return records


if __name__ == "__main__":
    args = tyro.cli(Args)
    data_path = f"data/maze2d-{args.maze}-local.hdf5"
    os.chdir(ROOT)
    record = Path(args.record)

    def save(result) -> None:
        saved = json.loads(record.read_text()) if record.exists() else {}
        save_atomically(saved | {f"{args.part} {args.maze}": result}, record)

    parts = {"imagined": lambda: imagined(args, data_path),
             "variants": lambda: variant_runs(args, data_path, save),
             "values": lambda: value_runs(args, data_path, save)}  # fmt: skip
    save(parts[args.part]())
    print(f"wrote {record}")
