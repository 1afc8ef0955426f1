"""Build D4RL-style offline datasets locally: train SAC on a gymnasium MuJoCo task and roll out its policies.

D4RL's recipe (Fu et al. 2020, Sec. 5): SAC is trained online; the policy that first reaches about a third of
the expert return is the "medium" policy, its replay buffer up to then is "medium-replay", the fully trained
policy is the "expert", "medium-expert" is medium followed by expert and "random" takes uniform random actions.
Each split is written as `{task}-{split}-local.hdf5` with D4RL's keys and dtypes, with a JSON report beside it.

    python tools/build_dataset.py --env Hopper-v4 --sac-steps 1000000
    python tools/build_dataset.py --env Hopper-v4 --sac-steps 1000000 --resume   # after an interruption
    python tools/build_dataset.py --env Hopper-v4 --splits medium --medium-size 20000   # SAC stops at the snapshot

The maze2d tasks follow D4RL's maze2d recipe instead (its generate_maze2d_datasets.py): a waypoint
controller plans over the maze's cells (breadth-first) and steers gymnasium-robotics' point mass with a
PD law towards random goals, one long stream of steps (new goals as goals are reached), with the
rewards relabelled to D4RL's fixed evaluation goal; it writes `maze2d-{maze}-local.hdf5`:

    python tools/build_dataset.py --env PointMaze_UMaze-v3          # 1e6 steps, D4RL's size

antmaze-umaze follows D4RL's and Minari's antmaze recipe: SAC trains a goal-reaching ant (gymnasium's
ant, as gymnasium-robotics' ant maze has it, paid for its progress towards goals drawn around it, the
goal's position relative to its own in its input); a planner over the maze's cells gives it waypoints
to D4RL's fixed goal. The policy that first reaches the goal in --medium-target (0.7) of the evaluation
episodes is the data's controller (SAC stops there, or at --sac-steps, the time box); it writes
`antmaze-umaze-local.hdf5` (1e6 noisy steps in 700-step episodes) and, in every case, the success
rate against SAC steps in `antmaze-umaze-local.sac.json`:

    python tools/build_dataset.py --env AntMaze_UMaze-v5 --sac-steps 300000

The builder's checkpoint is `{task}-local.checkpoint.pt` in --output-dir (keep it out of the repository); a
resumed run continues the same trajectory as an uninterrupted one. medium and medium-replay are written as soon
as the snapshot is taken; if the target is never reached, the other splits are still written and the script
ends with a one-line error (continue with --resume and a larger --sac-steps, or lower --medium-target).
"""

import contextlib
import copy
import io
import json
import os
import pickle
import platform
import random
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn.functional as F
import tyro
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from torch import nn

SPLITS = ("random", "medium", "medium-replay", "medium-expert", "expert")
Split = Literal["random", "medium", "medium-replay", "medium-expert", "expert"]


@dataclass
class Args:
    # --- experiment ---
    seed: int = 1
    """seed of SAC, of the environments and of every rollout; the same seed on the same machine repeats the build"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where SAC trains and the policies run: `auto` takes CUDA when it is available"""
    output_dir: str = "data"
    """folder of the HDF5 files, their JSON reports and the builder's checkpoint"""
    resume: bool = False
    """continue from the checkpoint in --output-dir (same env, seed and SAC settings; --sac-steps may grow)"""
    checkpoint_every: int = 10_000
    """save the builder's checkpoint (networks, optimizers, replay buffer, RNG states) every this many SAC steps"""
    log_every: int = 5_000
    """print a progress line every this many SAC steps"""
    torch_threads: int = 1
    """CPU threads of torch; SAC's small networks run fastest on one (more threads spin against each other)"""

    # --- data ---
    env: str = "Hopper-v4"
    """gymnasium MuJoCo environment: Hopper-v4, Walker2d-v4 or HalfCheetah-v4 (D4RL v2's model)"""
    max_episode_steps: int | None = None
    """time limit of every episode (None: the env's own, 1000, as in D4RL)"""
    splits: tuple[Split, ...] = SPLITS
    """splits to write"""
    random_size: int = 1_000_000
    """transitions of the random split (D4RL: 1e6)"""
    medium_size: int = 1_000_000
    """transitions of the medium split (D4RL: 1e6)"""
    expert_size: int = 1_000_000
    """transitions of the expert split (D4RL: 1e6)"""
    medium_replay_size: int = 0
    """0: the whole replay buffer up to the medium snapshot (D4RL); N: only its last episodes, at most N transitions"""
    medium_target: float | None = None
    """evaluation return that makes the medium snapshot (None: a third of D4RL's expert return of the task)"""
    compression: Literal["gzip", "none"] = "gzip"
    """HDF5 compression of the datasets (h5py reads gzip transparently; D4RL's own files are not compressed)"""

    # --- mazes (D4RL's recipes; --env PointMaze_UMaze-v3, _Medium-v3, _Large-v3, AntMaze_UMaze-v5) ---
    maze_size: int | None = None
    """steps of the maze stream (None: D4RL's 1e6, 2e6, 4e6 for umaze, medium, large; 1e6 for the ant)"""
    action_noise: float | None = None
    """std of the Gaussian noise on the controller's actions (None: Minari's, 0.5 point, 0.2 ant)"""
    reference_episodes: int = 100
    """episodes of the random policy and of the controller on the evaluation env (D4RL's 100)"""

    # --- SAC (CleanRL's sac_continuous_action.py defaults) ---
    sac_steps: int = 1_000_000
    """environment steps of SAC in total; the policy at the end is the expert"""
    learning_starts: int = 5_000
    """uniform random actions, and no updates, for this many first steps"""
    batch_size: int = 256
    """transitions per SAC update"""
    policy_lr: float = 3e-4
    """Adam learning rate of the actor"""
    q_lr: float = 1e-3
    """Adam learning rate of the twin Q critics and of the entropy temperature"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak weight of the target critics"""
    policy_frequency: int = 2
    """the actor and the temperature are updated every this many steps, that many times (delayed, as TD3)"""
    autotune: bool = True
    """tune the entropy temperature alpha to the target entropy -act_dim"""
    alpha: float = 0.2
    """the entropy temperature when --no-autotune"""

    # --- evaluation (the medium snapshot) ---
    eval_every: int = 5_000
    """evaluate the policy every this many SAC steps"""
    eval_episodes: int = 5
    """deterministic (mean-action) episodes per evaluation"""


# D4RL's reference returns of the normalized score (d4rl/infos.py), per task.
D4RL_RETURNS = {
    "hopper": {"random": -20.272305, "expert": 3234.3},
    "walker2d": {"random": 1.629008, "expert": 4592.3},
    "halfcheetah": {"random": -280.178953, "expert": 12135.0},
}
# The medium policy of D4RL reaches about a third of the expert's return.
MEDIUM_TARGETS = {task: returns["expert"] / 3 for task, returns in D4RL_RETURNS.items()}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
COLUMNS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
    "qpos",
    "qvel",
)


def normalized_score(task: str, episode_return: float) -> float:
    """D4RL normalized score, 0-100: 0 is a random policy, 100 an expert."""
    returns = D4RL_RETURNS[task]
    return 100.0 * (episode_return - returns["random"]) / (returns["expert"] - returns["random"])


def resolve_device(choice: str) -> torch.device:
    if choice == "cuda" and not torch.cuda.is_available():
        sys.exit("error: --device cuda but no CUDA device is available; use --device cpu or auto")
    return torch.device(
        "cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu"
    )


def make_env(env_id: str, max_episode_steps: int | None) -> gym.Env:
    try:
        return gym.make(env_id, max_episode_steps=max_episode_steps)
    except gym.error.Error as error:
        sys.exit(
            f"error: cannot make --env {env_id} ({error}); use Hopper-v4, Walker2d-v4 or HalfCheetah-v4"
        )


# --- SAC networks (CleanRL's sizes: two hidden layers of 256 ReLU units) ---
class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, 256),
            nn.ReLU(),
            nn.Linear(256, 256),
            nn.ReLU(),
            nn.Linear(256, 1),
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=1)).squeeze(1)  # (batch,)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy; the log-std is squashed into [LOG_STD_MIN, LOG_STD_MAX] as in CleanRL."""

    def __init__(self, obs_dim: int, act_dim: int, action_low: np.ndarray, action_high: np.ndarray):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU()
        )
        self.mean_head = nn.Linear(256, act_dim)
        self.log_std_head = nn.Linear(256, act_dim)
        low, high = (
            torch.as_tensor(action_low, dtype=torch.float32),
            torch.as_tensor(action_high, dtype=torch.float32),
        )
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.trunk(obs)
        squashed = torch.tanh(self.log_std_head(hidden))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (squashed + 1)
        return self.mean_head(hidden), log_std

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterized action and its log-probability under the squashed Gaussian (SAC, Haarnoja 2018, App. C)."""
        mean, log_std = self.distribution(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        pre_tanh = mean + log_std.exp() * noise
        squashed = torch.tanh(pre_tanh)
        gaussian_log_prob = -0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi)
        # change of variables through tanh and the affine rescale (the 1e-6 keeps the log finite at +-1)
        log_prob = gaussian_log_prob - torch.log(self.action_scale * (1 - squashed**2) + 1e-6)
        return squashed * self.action_scale + self.action_bias, log_prob.sum(1)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.distribution(obs)[0]) * self.action_scale + self.action_bias


class ReplayBuffer:
    """Every transition SAC sees, in order, with the simulator state before it (D4RL's infos/qpos, infos/qvel).

    Nothing is overwritten: D4RL's medium-replay split is the buffer up to the medium snapshot.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, qpos_dim: int, qvel_dim: int):
        self.size = 0
        self.data = {
            "observations": np.zeros((capacity, obs_dim), np.float32),
            "actions": np.zeros((capacity, act_dim), np.float32),
            "rewards": np.zeros(capacity, np.float32),
            "next_observations": np.zeros((capacity, obs_dim), np.float32),
            "terminals": np.zeros(capacity, bool),
            "timeouts": np.zeros(capacity, bool),
            "qpos": np.zeros((capacity, qpos_dim), np.float64),
            "qvel": np.zeros((capacity, qvel_dim), np.float64),
        }

    def add(self, **transition) -> None:
        for key, value in transition.items():
            self.data[key][self.size] = value
        self.size += 1

    def sample(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        index = torch.randint(self.size, (batch_size,)).numpy()
        keys = ("observations", "actions", "rewards", "next_observations", "terminals")
        return {
            key: torch.as_tensor(self.data[key][index], device=device, dtype=torch.float32)
            for key in keys
        }


def simulator_state(env: gym.Env) -> dict:
    """What a MuJoCo env needs to continue an episode exactly where it was (for the checkpoint)."""
    mujoco_env = env.unwrapped
    return {
        "qpos": torch.tensor(mujoco_env.data.qpos),
        "qvel": torch.tensor(mujoco_env.data.qvel),
        "qacc_warmstart": torch.tensor(mujoco_env.data.qacc_warmstart),
        "time": float(mujoco_env.data.time),
        "elapsed_steps": int(env._elapsed_steps),  # the TimeLimit wrapper's counter
        "np_random": json.dumps(mujoco_env.np_random.bit_generator.state),
        "goal": torch.tensor(getattr(mujoco_env, "goal", np.zeros(0))),  # GoalReachingAnt's
    }


def restore_simulator_state(env: gym.Env, state: dict) -> None:
    env.reset()  # the order-enforcing wrapper wants a reset before a step
    mujoco_env = env.unwrapped
    mujoco_env.set_state(state["qpos"].numpy(), state["qvel"].numpy())
    mujoco_env.data.qacc_warmstart[:] = state["qacc_warmstart"].numpy()
    mujoco_env.data.time = state["time"]
    env._elapsed_steps = state["elapsed_steps"]
    mujoco_env.np_random.bit_generator.state = json.loads(state["np_random"])
    if state["goal"].numel():
        mujoco_env.goal = state["goal"].numpy()


def collect_rollouts(
    env_id: str,
    max_episode_steps: int | None,
    num_transitions: int,
    policy: Actor | None,
    seed: int,
    device,
) -> dict[str, np.ndarray]:
    """`num_transitions` steps of a policy with sampled actions (as D4RL), or of uniform random actions if None.

    Episodes end at the env's terminal or time limit; the last one is cut wherever the size is reached and
    carries neither flag.
    """
    env = make_env(env_id, max_episode_steps)
    buffer = ReplayBuffer(num_transitions, env.observation_space.shape[0], env.action_space.shape[0],
                          env.unwrapped.data.qpos.size, env.unwrapped.data.qvel.size)  # fmt: skip
    rng = np.random.default_rng(seed)
    generator = torch.Generator(device=device).manual_seed(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(num_transitions):
        if policy is None:
            action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        else:
            with torch.no_grad():
                obs_tensor = torch.as_tensor(obs, dtype=torch.float32, device=device)[None]
                action = policy.sample(obs_tensor, generator)[0][0].cpu().numpy()
        qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(observations=obs, actions=action, rewards=reward, next_observations=next_obs,
                   terminals=terminated, timeouts=truncated and not terminated, qpos=qpos, qvel=qvel)  # fmt: skip
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    env.close()
    return buffer.data


def evaluate(actor: Actor, env: gym.Env, episodes: int, seed: int, device: torch.device) -> float:
    """Mean return of `episodes` episodes with the mean action, each reset with its own seed."""
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, episode_return = False, 0.0
        while not done:
            with torch.no_grad():
                action = actor.mean_action(
                    torch.as_tensor(obs, dtype=torch.float32, device=device)[None]
                )
            obs, reward, terminated, truncated, _ = env.step(action[0].cpu().numpy())
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
    return float(np.mean(returns))


def episode_returns(data: dict[str, np.ndarray]) -> np.ndarray:
    """Returns of the complete episodes (those ending in a terminal or a timeout)."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    sums = np.cumsum(data["rewards"], dtype=np.float64)
    return np.diff(np.concatenate([[0.0], sums[ends - 1]])) if len(ends) else np.zeros(0)


def write_split(path: Path, data: dict, report: dict, compression: str, score=None) -> None:
    """The HDF5 file with D4RL's keys and dtypes and its JSON report, each written atomically; `score`
    normalizes a return (None: D4RL's reference returns of the task)."""
    score = score or (lambda value: normalized_score(report["task"], value))
    returns = episode_returns(data)
    n = len(data["rewards"])
    report |= {
        "file": path.name,
        "transitions": n,
        "episodes": len(returns),
        "terminals": int(data["terminals"].sum()),
        "timeouts": int(data["timeouts"].sum()),
        "return_mean": float(returns.mean()) if len(returns) else None,
        "return_std": float(returns.std()) if len(returns) else None,
        "normalized_score": score(float(returns.mean())) if len(returns) else None,
        "returns_over": "complete episodes (ending in a terminal or a timeout); a size-cut last episode is left out",
    }
    options = {"compression": "gzip", "shuffle": True} if compression == "gzip" else {}
    path.parent.mkdir(parents=True, exist_ok=True)
    for target, writer in ((path, "hdf5"), (path.with_suffix(".json"), "json")):
        handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        os.close(handle)
        try:
            if writer == "hdf5":
                with h5py.File(tmp, "w") as file:
                    for key in (*COLUMNS, "goal"):
                        name = f"infos/{key}" if key in ("qpos", "qvel", "goal") else key
                        if key in data:
                            file.create_dataset(name, data=data[key][:n], **options)
            else:
                Path(tmp).write_text(json.dumps(report, indent=2) + "\n")
            os.chmod(tmp, 0o644)
            os.replace(tmp, target)
        finally:
            Path(tmp).unlink(missing_ok=True)
    print(
        f"wrote {path} ({n} transitions, {len(returns)} episodes, return {report['return_mean']})"
    )


def medium_replay_slice(
    buffer: ReplayBuffer, snapshot_step: int, size: int
) -> dict[str, np.ndarray]:
    """The buffer up to the snapshot; with `size`, only its last episodes that fit (starting at an episode start)."""
    begin = 0
    if size > 0 and snapshot_step > size:
        flags = buffer.data["terminals"][:snapshot_step] | buffer.data["timeouts"][:snapshot_step]
        starts = np.flatnonzero(flags) + 1
        starts = starts[(starts >= snapshot_step - size) & (starts < snapshot_step)]
        if len(starts) == 0:
            sys.exit(
                f"error: no whole episode fits in --medium-replay-size {size}; raise it (0 keeps the buffer)"
            )
        begin = starts[0]
    return {key: column[begin:snapshot_step] for key, column in buffer.data.items()}


# The maze2d tasks: D4RL's name, size and fixed evaluation goal (the cell marked G in D4RL's maze
# strings, (row, column) of gymnasium-robotics' map of the same layout).
MAZES = {
    "PointMaze_UMaze-v3": ("maze2d-umaze", 1_000_000, (1, 1)),
    "PointMaze_Medium-v3": ("maze2d-medium", 2_000_000, (6, 6)),
    "PointMaze_Large-v3": ("maze2d-large", 4_000_000, (7, 9)),
}
GOAL_RADIUS = 0.45  # gymnasium-robotics' sparse reward: 1 within this distance of the goal


def make_maze_env(env_id: str, evaluation: bool, max_episode_steps: int | None = None) -> gym.Env:
    """A gymnasium-robotics point maze: for data, a continuing task whose goal moves on when reached;
    for evaluation, D4RL's protocol (a fixed goal, the episode length of the env, no termination)."""
    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a note on its Adroit envs
        import gymnasium_robotics  # registers the mazes (imported only for a maze)

    gym.register_envs(gymnasium_robotics)
    if not evaluation:
        return gym.make(env_id, continuing_task=True, reset_target=True,
                        max_episode_steps=max_episode_steps)  # fmt: skip
    maze_map = [list(row) for row in gym.spec(env_id).kwargs["maze_map"]]
    row, column = MAZES[env_id][2]
    maze_map[row][column] = "g"
    return gym.make(env_id, maze_map=maze_map, continuing_task=True, reset_target=False)


class WaypointController:
    """D4RL's maze2d controller: the shortest path over the maze's cells to the goal, then a PD law
    a = 10 (waypoint - position) - 1 velocity towards each waypoint (cell centers jittered by up to
    0.2, as D4RL's), the goal itself last; a waypoint is passed within 0.1 of it."""

    def __init__(self, maze):
        self.maze, self.goal, self.waypoints = maze, None, []

    def plan(self, position: np.ndarray, goal: np.ndarray) -> None:
        start, end = (tuple(self.maze.cell_xy_to_rowcol(xy)) for xy in (position, goal))
        previous, frontier = {start: None}, [start]
        for cell in frontier:  # breadth-first search over the free cells
            for step in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                row, column = cell[0] + step[0], cell[1] + step[1]
                if self.maze.maze_map[row][column] != 1 and (row, column) not in previous:
                    previous[(row, column)] = cell
                    frontier.append((row, column))
        path, cell = [], end
        while cell != start:
            path.append(cell)
            cell = previous[cell]
        jitter = np.random.uniform(size=(len(path), 2)) * 0.2
        self.waypoints = [
            self.maze.cell_rowcol_to_xy(np.array(c)) - j for c, j in zip(path[::-1], jitter)
        ]
        self.waypoints[-1:] = [goal.copy()]
        self.goal = goal.copy()

    def act(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        position, velocity = observation[:2], observation[2:]
        if self.goal is None or np.linalg.norm(goal - self.goal) > 1e-6:
            self.plan(position, goal)
        if len(self.waypoints) > 1 and np.linalg.norm(self.waypoints[0] - position) <= 0.1:
            self.waypoints.pop(0)
        return np.clip(10.0 * (self.waypoints[0] - position) - 1.0 * velocity, -1.0, 1.0)


def maze_returns(env_id: str, policy, episodes: int, seed: int) -> list[float]:
    """Undiscounted returns on the evaluation env, episode i reset with seed + i."""
    env, returns = make_maze_env(env_id, evaluation=True), []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return returns


def build_maze(args: Args, command: str) -> None:
    """One long stream of the noisy controller towards random goals, cut into episodes where a goal is
    reached (Minari's cut; D4RL's files mark the same ends), rewards relabelled to the evaluation goal."""
    name, d4rl_size, goal_cell = MAZES[args.env]
    size = args.maze_size or d4rl_size
    start = time.time()
    env = make_maze_env(args.env, evaluation=False, max_episode_steps=size + 1)
    maze = env.unwrapped.maze
    eval_goal = maze.cell_rowcol_to_xy(np.array(goal_cell))
    controller, rng = WaypointController(maze), np.random.default_rng(args.seed)
    np.random.seed(args.seed)  # the waypoints' jitter
    noise = 0.5 if args.action_noise is None else args.action_noise
    obs, _ = env.reset(seed=args.seed)
    columns = {key: [] for key in ("observations", "actions", "next_observations", "timeouts",
                                   "qpos", "qvel", "goal")}  # fmt: skip
    for step in range(size):
        action = controller.act(obs["observation"], obs["desired_goal"])
        action = np.clip(action + noise * rng.standard_normal(2), -1.0, 1.0)
        next_obs, _, _, _, info = env.step(action)
        for key, value in (("observations", obs["observation"]), ("actions", action),
                           ("next_observations", next_obs["observation"]),
                           ("timeouts", bool(info["success"])), ("qpos", obs["observation"][:2]),
                           ("qvel", obs["observation"][2:]), ("goal", obs["desired_goal"])):  # fmt: skip
            columns[key].append(value)
        obs = next_obs
        if (step + 1) % args.log_every == 0:
            print(f"maze step {step + 1}/{size} | {(step + 1) / (time.time() - start):.0f} steps/s")
    env.close()
    data = {key: np.array(value, dtype=bool if key == "timeouts" else np.float32)
            for key, value in columns.items()}  # fmt: skip
    data["timeouts"][-1] = True  # the stream's end
    # D4RL's relabelling: the sparse reward of the evaluation goal, on the position the step reaches
    # (where the evaluation env computes its reward).
    distance = np.linalg.norm(data["next_observations"][:, :2] - eval_goal, axis=1)
    data["rewards"] = (distance <= GOAL_RADIUS).astype(np.float32)
    data["terminals"] = np.zeros(
        size, dtype=bool
    )  # reaching a goal ends no episode in D4RL's maze2d
    build_s = time.time() - start
    controller = WaypointController(make_maze_env(args.env, evaluation=True).unwrapped.maze)
    seeds = args.seed + 10_000  # reference episodes apart from the data's
    expert = maze_returns(args.env, lambda o: controller.act(o["observation"], o["desired_goal"]),
                          args.reference_episodes, seeds)  # fmt: skip
    action_rng = np.random.default_rng(seeds)
    random_returns = maze_returns(args.env, lambda o: action_rng.uniform(-1, 1, 2),
                                  args.reference_episodes, seeds)  # fmt: skip
    reference = {"random": float(np.mean(random_returns)), "expert": float(np.mean(expert))}
    report = {
        "task": name, "env": args.env, "recipe": "D4RL maze2d: waypoint controller, sparse rewards "
        "relabelled to the evaluation goal", "evaluation_goal_cell": list(goal_cell),
        "evaluation_goal_xy": eval_goal.tolist(), "goal_radius": GOAL_RADIUS,
        "action_noise": noise, "seed": args.seed, "command": command,
        "goals_reached": int(data["timeouts"][:-1].sum()), "reward_steps": int(data["rewards"].sum()),
        "reference_returns": reference | {"episodes": args.reference_episodes, "random_policy":
                                          "uniform actions", "expert_policy": "the controller, no noise"},
        "build_s": build_s, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
    }  # fmt: skip
    # No normalized score of the data's episodes: they run from goal to goal, not 300-800 steps.
    write_split(Path(args.output_dir) / f"{name}-local.hdf5", data, report, args.compression,
                score=lambda value: None)  # fmt: skip


# --- antmaze: D4RL's and Minari's recipe, a goal-reaching ant that a planner drives to the goal ---
# D4RL's name, the goal and reset cells of Minari's umaze data map ((row, column); the walls of
# gymnasium-robotics' U_MAZE), the episode length of its data and evaluation.
ANT_MAZES = {"AntMaze_UMaze-v5": ("antmaze-umaze", (1, 1), (3, 1), 700)}
ANT_GOAL_DISTANCE = 6.0  # the goal-reaching ant's goals are drawn up to this far (a cell is 4)
ANT_WAYPOINT_RADIUS = 1.0  # a waypoint of the planner is passed within this distance
ANT_PROGRESS_WEIGHT = 10.0  # of the progress towards the goal (Minari's forward_reward_scale)


class GoalReachingAnt(AntEnv):
    """Gymnasium's ant as gymnasium-robotics' ant maze has it (its x, y in the state, no contact
    forces), paid for its progress towards a goal drawn up to ANT_GOAL_DISTANCE from it (per second,
    times ANT_PROGRESS_WEIGHT), which moves on when reached (within GOAL_RADIUS), plus the ant's own
    survival reward and control cost: without the weight, SAC's ant learns to stand still. Its
    observation: the ant's 27 numbers after its x, y, then the goal relative to its x, y (the input of
    Minari's goal-reaching ant); an unhealthy ant (fallen, flipped) ends the episode, as the ant's."""

    def __init__(self, **kwargs):
        self.goal = np.zeros(2)
        super().__init__(exclude_current_positions_from_observation=False,
                         include_cfrc_ext_in_observation=False, **kwargs)  # fmt: skip
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (29,), np.float64)

    def _get_obs(self) -> np.ndarray:
        state = super()._get_obs()  # x, y, then the 27
        return np.concatenate([state[2:], self.goal - state[:2]])

    def draw_goal(self) -> None:
        angle, radius = (
            self.np_random.uniform(0, 2 * np.pi),
            self.np_random.uniform(1, ANT_GOAL_DISTANCE),
        )
        self.goal = self.data.qpos[:2] + radius * np.array([np.cos(angle), np.sin(angle)])

    def reset_model(self) -> np.ndarray:
        super().reset_model()
        self.draw_goal()
        return self._get_obs()

    def step(self, action):
        before = np.linalg.norm(self.goal - self.data.qpos[:2])
        observation, _, terminated, truncated, info = super().step(action)
        distance = np.linalg.norm(self.goal - self.data.qpos[:2])
        progress = ANT_PROGRESS_WEIGHT * (before - distance) / self.dt
        reward = progress + info["reward_survive"] + info["reward_ctrl"]
        if distance <= GOAL_RADIUS:
            self.draw_goal()
            observation = self._get_obs()
        return observation, reward, terminated, truncated, info


gym.register("GoalReachingAnt-v0", entry_point=GoalReachingAnt, max_episode_steps=1000)


def make_ant_maze_env(env_id: str) -> gym.Env:
    """The ant maze as Minari's antmaze data and D4RL's evaluation have it: the reset and goal cells
    marked, a continuing task whose goal stays, the ant's 27 numbers (v5 would add contact forces)."""
    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a note on its Adroit envs
        import gymnasium_robotics  # registers the mazes (imported only for a maze)

    gym.register_envs(gymnasium_robotics)
    _, goal_cell, reset_cell, episode_steps = ANT_MAZES[env_id]
    maze_map = [list(row) for row in gym.spec(env_id).kwargs["maze_map"]]
    maze_map[goal_cell[0]][goal_cell[1]], maze_map[reset_cell[0]][reset_cell[1]] = "g", "r"
    return gym.make(env_id, maze_map=maze_map, continuing_task=True, reset_target=False,
                    include_cfrc_ext_in_observation=False, max_episode_steps=episode_steps)  # fmt: skip


class AntWaypointController(WaypointController):
    """D4RL's antmaze controller: the planner's waypoints (WaypointController.plan) to the goal, each
    followed by the goal-reaching ant's policy (its mean action) given the waypoint as its goal."""

    def __init__(self, maze, actor: "Actor", device: torch.device):
        super().__init__(maze)
        self.actor, self.device = actor, device

    def act(self, observation: dict, goal: np.ndarray) -> np.ndarray:
        position = observation["achieved_goal"]
        if self.goal is None or np.linalg.norm(goal - self.goal) > 1e-6:
            self.plan(position, goal)
        passed = np.linalg.norm(self.waypoints[0] - position) <= ANT_WAYPOINT_RADIUS
        if len(self.waypoints) > 1 and passed:
            self.waypoints.pop(0)
        state = np.concatenate([observation["observation"], self.waypoints[0] - position])
        with torch.no_grad():
            state = torch.as_tensor(state, dtype=torch.float32, device=self.device)[None]
            return self.actor.mean_action(state)[0].cpu().numpy()


def ant_maze_success(env_id: str, controller, episodes: int, seed: int) -> float:
    """The share of episodes that reach the goal cell's centre (within GOAL_RADIUS; no jitter) from
    the reset cell, episode i reset with seed + i: D4RL's antmaze score over 100. controller None:
    uniform random actions."""
    env, successes, rng = make_ant_maze_env(env_id), 0, np.random.default_rng(seed)
    goal = env.unwrapped.maze.cell_rowcol_to_xy(np.array(ANT_MAZES[env_id][1]))
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        reached, done = False, False
        if controller is not None:
            controller.goal = None  # a new plan from where the episode starts
        while not (reached or done):
            action = rng.uniform(-1, 1, 8) if controller is None else controller.act(obs, goal)
            obs, _, terminated, truncated, _ = env.step(action)
            reached = np.linalg.norm(obs["achieved_goal"] - goal) <= GOAL_RADIUS
            done = terminated or truncated
        successes += bool(reached)
    env.close()
    return successes / episodes


def build_ant_maze(args: Args, env_id: str, command: str, actor, device, sac: dict) -> None:
    """Minari's antmaze stream: the noisy controller from the reset cell to the goal, which it keeps
    on reaching, in episodes of the env's length; rewards relabelled to the goal cell's centre (D4RL's
    relabelling, on the position each step reaches); no terminals (a continuing task)."""
    name, goal_cell, _, _ = ANT_MAZES[env_id]
    size = args.maze_size or 1_000_000
    noise = 0.2 if args.action_noise is None else args.action_noise  # Minari's antmaze noise
    start, env = time.time(), make_ant_maze_env(env_id)
    maze = env.unwrapped.maze
    goal, rng = maze.cell_rowcol_to_xy(np.array(goal_cell)), np.random.default_rng(args.seed)
    np.random.seed(args.seed)  # the waypoints' jitter
    controller, (obs, _) = AntWaypointController(maze, actor, device), env.reset(seed=args.seed)
    columns = {key: [] for key in ("observations", "actions", "next_observations", "timeouts",
                                   "qpos", "qvel", "goal")}  # fmt: skip
    episode = 0
    for step in range(size):
        action = controller.act(obs, goal) + noise * rng.standard_normal(8)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        state, next_state = (
            np.concatenate([o["achieved_goal"], o["observation"]]) for o in (obs, next_obs)
        )
        for key, value in (("observations", state), ("actions", action), ("next_observations", next_state),
                           ("timeouts", truncated), ("qpos", state[:15]), ("qvel", state[15:]),
                           ("goal", obs["desired_goal"])):  # fmt: skip
            columns[key].append(value)
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            controller.goal = None
        if (step + 1) % args.log_every == 0:
            print(
                f"ant maze step {step + 1}/{size} | {(step + 1) / (time.time() - start):.0f} steps/s"
            )
    env.close()
    data = {key: np.array(value, dtype=bool if key == "timeouts" else np.float32)
            for key, value in columns.items()}  # fmt: skip
    data["timeouts"][-1] = True  # the stream's end
    distance = np.linalg.norm(data["next_observations"][:, :2] - goal, axis=1)
    data["rewards"] = (distance <= GOAL_RADIUS).astype(np.float32)
    data["terminals"] = np.zeros(size, dtype=bool)
    build_s = time.time() - start
    seeds, episodes = args.seed + 20_000, args.reference_episodes  # apart from SAC's evaluations
    success = {"episodes": episodes, "random": ant_maze_success(env_id, None, episodes, seeds),
               "controller": ant_maze_success(env_id, controller, episodes, seeds)}  # fmt: skip
    report = {
        "task": name, "env": env_id, "recipe": "D4RL and Minari antmaze: waypoints over the "
        "cells, a SAC goal-reaching ant, sparse rewards relabelled to the evaluation goal",
        "evaluation_goal_cell": list(goal_cell), "evaluation_goal_xy": goal.tolist(),
        "goal_radius": GOAL_RADIUS, "action_noise": noise, "seed": args.seed, "command": command,
        "reward_steps": int(data["rewards"].sum()), "success_rate": success, "sac": sac,
        "build_s": build_s, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
    }  # fmt: skip
    write_split(Path(args.output_dir) / f"{name}-local.hdf5", data, report, args.compression,
                score=lambda value: None)  # fmt: skip


def write_json(path: Path, record: dict) -> None:
    """A JSON record, written atomically (an interrupted run leaves the last whole one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(handle)
    try:
        Path(tmp).write_text(json.dumps(record, indent=2) + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def save_atomically(payload: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(handle)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


if __name__ == "__main__":
    args = tyro.cli(Args)
    command = shlex.join(["python", *sys.argv])
    if args.env in MAZES:
        for flag, value in (("--maze-size", args.maze_size or 1), ("--log-every", args.log_every),
                            ("--reference-episodes", args.reference_episodes)):  # fmt: skip
            if value < 1:
                sys.exit(f"error: {flag} must be at least 1 (got {value})")
        if (args.action_noise or 0) < 0:
            sys.exit(f"error: --action-noise must be at least 0 (got {args.action_noise})")
        build_maze(args, command)
        sys.exit(0)
    # the ant maze: SAC trains the goal-reaching ant; its snapshot at the target drives the data
    ant_maze = args.env if args.env in ANT_MAZES else None
    task = ANT_MAZES[ant_maze][0] if ant_maze else args.env.split("-")[0].lower()
    if task not in D4RL_RETURNS and not ant_maze:
        sys.exit(f"error: --env {args.env} is not a D4RL task; use Hopper-v4, Walker2d-v4, "
                 f"HalfCheetah-v4, a point maze or {', '.join(ANT_MAZES)}")  # fmt: skip
    if ant_maze:
        args.splits, sac_env = ("medium",), "GoalReachingAnt-v0"  # its one file: the controller's
    else:
        sac_env = args.env
    for flag, value in [("--sac-steps", args.sac_steps), ("--learning-starts", args.learning_starts),
                        ("--batch-size", args.batch_size), ("--eval-every", args.eval_every),
                        ("--eval-episodes", args.eval_episodes), ("--checkpoint-every", args.checkpoint_every),
                        ("--log-every", args.log_every), ("--policy-frequency", args.policy_frequency),
                        ("--torch-threads", args.torch_threads)]:  # fmt: skip
        if value < 1:
            sys.exit(f"error: {flag} must be at least 1 (got {value})")
    for split, size in [
        ("random", args.random_size),
        ("medium", args.medium_size),
        ("expert", args.expert_size),
    ]:
        if size < 1 and (
            split in args.splits or (split != "random" and "medium-expert" in args.splits)
        ):
            sys.exit(f"error: --{split}-size must be at least 1 (got {size})")
    if args.medium_replay_size < 0:
        sys.exit(
            f"error: --medium-replay-size must be 0 (the whole buffer) or more (got {args.medium_replay_size})"
        )
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        sys.exit(f"error: --max-episode-steps must be at least 1 (got {args.max_episode_steps})")
    if not args.splits:
        sys.exit(f"error: --splits is empty; choose some of {', '.join(SPLITS)}")
    default_target = 0.7 if ant_maze else MEDIUM_TARGETS.get(task)  # the ant: a success rate
    medium_target = default_target if args.medium_target is None else args.medium_target
    device = resolve_device(args.device)
    torch.set_num_threads(args.torch_threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    output_dir = Path(args.output_dir)
    checkpoint_path = output_dir / f"{task}-local.checkpoint.pt"
    if output_dir.exists() and not output_dir.is_dir():
        sys.exit(f"error: --output-dir {output_dir} is a file, not a folder")

    env = make_env(sac_env, args.max_episode_steps)
    eval_env = make_env(sac_env, args.max_episode_steps)
    max_episode_steps = env.spec.max_episode_steps
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    actor = Actor(obs_dim, act_dim, low, high).to(device)
    qf1, qf2 = SoftQNetwork(obs_dim, act_dim).to(device), SoftQNetwork(obs_dim, act_dim).to(device)
    qf1_target, qf2_target = copy.deepcopy(qf1), copy.deepcopy(qf2)
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    target_entropy = -float(act_dim)  # SAC's heuristic: -dim(A)
    log_alpha = torch.zeros(1, requires_grad=True, device=device)
    alpha_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr)
    alpha = log_alpha.exp().item() if args.autotune else args.alpha
    action_rng = np.random.default_rng(args.seed)  # the uniform actions before learning starts
    # What must match for --resume to continue the same run (--sac-steps, sizes and the target may change).
    config = {
        "env": sac_env, "max_episode_steps": max_episode_steps, "seed": args.seed,
        "learning_starts": args.learning_starts, "batch_size": args.batch_size, "policy_lr": args.policy_lr,
        "q_lr": args.q_lr, "gamma": args.gamma, "tau": args.tau, "policy_frequency": args.policy_frequency,
        "autotune": args.autotune, "alpha": args.alpha,
    }  # fmt: skip

    step, medium_actor, medium, written, elapsed, evaluations = 0, None, None, [], 0.0, []
    episode_return, last_episode_return, last_eval = 0.0, float("nan"), float("nan")
    if args.resume:
        if not checkpoint_path.exists():
            sys.exit(
                f"error: --resume but no checkpoint at {checkpoint_path}; start without --resume"
            )
        try:  # onto the CPU: load_state_dict moves each network's part to its device
            state = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as error:  # a damaged file
            sys.exit(
                f"error: cannot read the checkpoint {checkpoint_path} ({type(error).__name__}); start over"
            )
        changed = next((key for key in config if state["config"].get(key) != config[key]), None)
        if changed is not None:
            sys.exit(f"error: {checkpoint_path} was made with --{changed.replace('_', '-')} "
                     f"{state['config'][changed]}, not {config[changed]}; use the same settings to resume")  # fmt: skip
        step = state["step"]
        for module, key in [(actor, "actor"), (qf1, "qf1"), (qf2, "qf2"), (qf1_target, "qf1_target"),
                            (qf2_target, "qf2_target"), (actor_optimizer, "actor_optimizer"),
                            (q_optimizer, "q_optimizer"), (alpha_optimizer, "alpha_optimizer")]:  # fmt: skip
            module.load_state_dict(state[key])
        with torch.no_grad():
            log_alpha.copy_(state["log_alpha"])
        alpha = log_alpha.exp().item() if args.autotune else args.alpha
        medium, written, elapsed = state["medium"], state["written"], state["elapsed"]
        evaluations = state["evaluations"]
        if state["medium_actor"] is not None:
            medium_actor = Actor(obs_dim, act_dim, low, high).to(device)
            medium_actor.load_state_dict(state["medium_actor"])
        episode_return, last_episode_return, last_eval = state["episode_return"], state["last_episode_return"], state["last_eval"]  # fmt: skip
        restore_simulator_state(env, state["simulator"])
        obs = state["obs"].numpy()
        action_rng.bit_generator.state = json.loads(state["action_rng"])
        torch.set_rng_state(state["torch_rng"].cpu())
        if device.type == "cuda" and "cuda_rng" in state:  # one made on a CPU keeps its CUDA seed
            torch.cuda.set_rng_state(state["cuda_rng"])
        more = (
            ""
            if step < args.sac_steps
            else f" (no more training: raise --sac-steps above {step} for that)"
        )
        print(f"resuming from SAC step {step} of {checkpoint_path}{more}")
    else:
        if checkpoint_path.exists():
            sys.exit(
                f"error: a checkpoint exists at {checkpoint_path}; pass --resume to continue it, or delete it"
            )
        obs, _ = env.reset(seed=args.seed)
    buffer = ReplayBuffer(max(args.sac_steps, step), obs_dim, act_dim, env.unwrapped.data.qpos.size,
                          env.unwrapped.data.qvel.size)  # fmt: skip
    if args.resume:
        buffer.size = step
        for key, column in state["buffer"].items():
            buffer.data[key][:step] = column.numpy()
        del state

    # Without an expert split nothing needs SAC past the medium snapshot, so it stops there.
    needs_final_policy = "expert" in args.splits or "medium-expert" in args.splits

    def provenance(split: str, policy_steps: int | None) -> dict:
        return {
            "env": args.env, "task": task, "split": split, "seed": args.seed, "max_episode_steps": max_episode_steps,
            "policy_sac_steps": policy_steps, "sac_steps_at_snapshot": medium["step"] if medium else None,
            "sac_steps_total": args.sac_steps if needs_final_policy else step, "medium_target": medium["target"] if medium else medium_target,
            "medium_eval_return": medium["eval_return"] if medium else None,
            "sac_wall_time_s_at_snapshot": medium["wall_time_s"] if medium else None,
            "command": command, "device": str(device),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads",
        }  # fmt: skip

    def output_path(split: str) -> Path:
        return output_dir / f"{task}-{split}-local.hdf5"

    def save_checkpoint() -> None:
        modules = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
                   "actor_optimizer": actor_optimizer, "q_optimizer": q_optimizer, "alpha_optimizer": alpha_optimizer}  # fmt: skip
        payload = {key: module.state_dict() for key, module in modules.items()}
        payload |= {
            "config": config, "step": step, "log_alpha": log_alpha.detach(), "medium": medium, "written": written,
            "medium_actor": medium_actor.state_dict() if medium_actor is not None else None,
            "elapsed": elapsed + time.time() - start_time, "episode_return": episode_return,
            "last_episode_return": last_episode_return, "last_eval": last_eval, "evaluations": evaluations,
            "simulator": simulator_state(env), "obs": torch.tensor(obs),
            "buffer": {key: torch.from_numpy(column[:step]) for key, column in buffer.data.items()},
            "action_rng": json.dumps(action_rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
        }  # fmt: skip
        if device.type == "cuda":
            payload["cuda_rng"] = torch.cuda.get_rng_state()
        save_atomically(payload, checkpoint_path)

    def sac_record() -> dict:  # the ant's: its success rate against SAC steps
        return {"env": sac_env, "evaluations": evaluations, "evaluation_episodes": args.eval_episodes,
                "target": medium_target, "snapshot": medium, "command": command, "device": str(device),
                "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads"}  # fmt: skip

    def write_medium_splits() -> None:
        """medium (rollouts of the snapshot policy) and medium-replay (the buffer up to the snapshot);
        for the ant maze, the maze's data driven by the snapshot."""
        if ant_maze and "medium" not in written:
            build_ant_maze(args, ant_maze, command, medium_actor, device, sac_record())
            written.append("medium")
        if "medium" in args.splits and "medium" not in written:
            data = collect_rollouts(args.env, args.max_episode_steps, args.medium_size, medium_actor, args.seed + 1, device)  # fmt: skip
            write_split(
                output_path("medium"), data, provenance("medium", medium["step"]), args.compression
            )
            written.append("medium")
        if "medium-replay" in args.splits and "medium-replay" not in written:
            data = medium_replay_slice(buffer, medium["step"], args.medium_replay_size)
            report = provenance("medium-replay", None) | {
                "buffer_transitions_at_snapshot": medium["step"]
            }
            write_split(output_path("medium-replay"), data, report, args.compression)
            written.append("medium-replay")

    print(f"SAC on {args.env} ({obs_dim} obs, {act_dim} actions, time limit {max_episode_steps}) for {args.sac_steps} "
          f"steps on {device}; medium target {medium_target:.1f}; splits {', '.join(args.splits)} -> {output_dir}")  # fmt: skip
    if "random" in args.splits and "random" not in written:
        data = collect_rollouts(
            args.env, args.max_episode_steps, args.random_size, None, args.seed + 3, device
        )
        write_split(output_path("random"), data, provenance("random", 0), args.compression)
        written.append("random")

    start_time = time.time()
    window_start, window_step = time.time(), step
    while step < args.sac_steps and (needs_final_policy or medium is None):
        # --- act and store the transition ---
        if step < args.learning_starts:
            action = action_rng.uniform(low, high).astype(np.float32)
        else:
            with torch.no_grad():
                actions = actor.sample(
                    torch.as_tensor(obs, dtype=torch.float32, device=device)[None]
                )[0]
            action = actions[0].cpu().numpy()
        qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(observations=obs, actions=action, rewards=reward, next_observations=next_obs,
                   terminals=terminated, timeouts=truncated and not terminated, qpos=qpos, qvel=qvel)  # fmt: skip
        episode_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            last_episode_return, episode_return = episode_return, 0.0
            obs, _ = env.reset()
        step += 1

        # --- SAC updates (Haarnoja et al. 2018, with CleanRL's delayed actor updates) ---
        if step > args.learning_starts:
            batch = buffer.sample(args.batch_size, device)
            with torch.no_grad():
                next_actions, next_log_probs = actor.sample(batch["next_observations"])
                next_q = torch.min(
                    qf1_target(batch["next_observations"], next_actions),
                    qf2_target(batch["next_observations"], next_actions),
                )
                # bootstrap through time-limit cuts, not through true terminals
                target_q = batch["rewards"] + args.gamma * (1 - batch["terminals"]) * (
                    next_q - alpha * next_log_probs
                )
            q_loss = F.mse_loss(
                qf1(batch["observations"], batch["actions"]), target_q
            ) + F.mse_loss(qf2(batch["observations"], batch["actions"]), target_q)
            q_optimizer.zero_grad()
            q_loss.backward()
            q_optimizer.step()

            if step % args.policy_frequency == 0:
                (
                    qf1.requires_grad_(False),
                    qf2.requires_grad_(False),
                )  # the actor loss needs no critic gradients
                for _ in range(args.policy_frequency):
                    actions, log_probs = actor.sample(batch["observations"])
                    q_pi = torch.min(
                        qf1(batch["observations"], actions), qf2(batch["observations"], actions)
                    )
                    actor_loss = (alpha * log_probs - q_pi).mean()
                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()
                    if args.autotune:
                        with torch.no_grad():
                            log_probs = actor.sample(batch["observations"])[1]
                        alpha_loss = (-log_alpha.exp() * (log_probs + target_entropy)).mean()
                        alpha_optimizer.zero_grad()
                        alpha_loss.backward()
                        alpha_optimizer.step()
                        alpha = log_alpha.exp().item()
                qf1.requires_grad_(True), qf2.requires_grad_(True)

            with torch.no_grad():
                for network, target in ((qf1, qf1_target), (qf2, qf2_target)):
                    for param, target_param in zip(network.parameters(), target.parameters()):
                        target_param.lerp_(param, args.tau)

        # --- evaluation and the medium snapshot ---
        if step % args.eval_every == 0:
            if (
                ant_maze
            ):  # the share of maze episodes in which the planner and the policy reach the goal
                controller = AntWaypointController(
                    make_ant_maze_env(ant_maze).unwrapped.maze, actor, device
                )
                last_eval = ant_maze_success(
                    ant_maze, controller, args.eval_episodes, args.seed + 10_000
                )
                evaluations.append([step, last_eval, elapsed + time.time() - start_time])
                write_json(output_dir / f"{task}-local.sac.json", sac_record())
            else:
                last_eval = evaluate(
                    actor, eval_env, args.eval_episodes, args.seed + 10_000, device
                )
            if medium is None and last_eval >= medium_target:
                wall = elapsed + time.time() - start_time
                medium = {
                    "step": step,
                    "eval_return": last_eval,
                    "target": medium_target,
                    "wall_time_s": wall,
                }
                medium_actor = copy.deepcopy(actor).requires_grad_(False)
                print(f"medium target {medium_target:.1f} reached at SAC step {step} (evaluation return "
                      f"{last_eval:.1f}, {wall / 60:.1f} min of SAC): snapshot taken")  # fmt: skip
                write_medium_splits()
        last = step == args.sac_steps or (medium is not None and not needs_final_policy)
        if step % args.log_every == 0 or last:
            speed = (step - window_step) / max(time.time() - window_start, 1e-9)
            window_start, window_step = time.time(), step
            print(f"step {step}/{args.sac_steps} | {speed:.0f} steps/s | last episode return {last_episode_return:.1f} "
                  f"| last evaluation return {last_eval:.1f} | alpha {alpha:.3f}", flush=True)  # fmt: skip
        if step % args.checkpoint_every == 0 or last:
            save_checkpoint()

    # --- the splits of the final policy ---
    stopped = (
        ""
        if needs_final_policy
        else " (no expert split asked for: stopped after the medium snapshot)"
    )
    print(f"SAC done at step {step}{stopped}; --resume with a larger --sac-steps or other --splits continues "
          f"{checkpoint_path}")  # fmt: skip
    expert_data = None
    if "expert" in args.splits or ("medium-expert" in args.splits and medium is not None):
        expert_data = collect_rollouts(
            args.env, args.max_episode_steps, args.expert_size, actor, args.seed + 2, device
        )
    if "expert" in args.splits:
        write_split(
            output_path("expert"), expert_data, provenance("expert", step), args.compression
        )
    needs_medium = [
        split for split in ("medium", "medium-replay", "medium-expert") if split in args.splits
    ]
    if medium is None and needs_medium:
        sys.exit(f"error: the medium target {medium_target:.1f} was never reached in {step} SAC steps (last "
                 f"evaluation {last_eval:.1f}), so {', '.join(needs_medium)} were not written; continue with --resume "
                 f"and a larger --sac-steps, or lower --medium-target")  # fmt: skip
    write_medium_splits()  # after a --resume that asks for more splits
    if "medium-expert" in args.splits:
        # the same medium rollouts as the medium file (same policy and seed), less the size-cut last episode so
        # that it does not run into the first expert episode without a flag
        medium_data = collect_rollouts(args.env, args.max_episode_steps, args.medium_size, medium_actor, args.seed + 1, device)  # fmt: skip
        medium_ends = np.flatnonzero(medium_data["terminals"] | medium_data["timeouts"]) + 1
        keep = int(medium_ends[-1]) if len(medium_ends) else 0
        joined = {
            key: np.concatenate([medium_data[key][:keep], expert_data[key]]) for key in COLUMNS
        }
        report = provenance("medium-expert", step) | {"medium_transitions": int(keep), "expert_transitions": args.expert_size}  # fmt: skip
        write_split(output_path("medium-expert"), joined, report, args.compression)
