"""The sparse-reward mazes: tools/build_dataset.py's maze2d recipe on a tiny real build, and every
script end to end on the file it writes."""

import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import ROOT, run_script

import dwm_td3bc
import train_dwm as dwm

BUILD = ("--env", "PointMaze_UMaze-v3", "--maze-size", "3000", "--reference-episodes", "2")
RL = ("--num-iterations", "20", "--eval-every", "20", "--eval-episodes", "1", "--log-every", "10")


@pytest.fixture(scope="module")
def maze_file(tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("maze")
    result = run_script("tools/build_dataset.py", *BUILD, "--output-dir", output_dir)
    assert result.returncode == 0, result.stderr
    return output_dir / "maze2d-umaze-local.hdf5"


def test_the_controller_reaches_its_goals_and_the_rewards_are_the_evaluation_goals(maze_file):
    with h5py.File(maze_file) as file:
        data = {key: file[key][()] for key in (*dwm.D4RL_KEYS, "infos/goal")}
    report = json.loads(maze_file.with_suffix(".json").read_text())
    position = data["next_observations"][:, :2]
    reached = np.flatnonzero(data["timeouts"][:-1])  # an episode ends where its goal is reached
    assert len(reached) >= 20 and report["goals_reached"] == len(reached)
    assert (np.linalg.norm(position[reached] - data["infos/goal"][reached], axis=1) <= 0.45).all()
    assert not data["terminals"].any()  # D4RL's maze2d: reaching a goal is not a terminal state
    # the stream goes on across a reached goal: the next step starts where this one ended
    assert np.allclose(data["observations"][reached + 1], data["next_observations"][reached])
    # rewards relabelled to the fixed evaluation goal (the cell marked G in D4RL's umaze), not the
    # goals the controller was steering to
    goal = np.array(report["evaluation_goal_xy"])
    assert goal.tolist() == [-1.0, 1.0]
    expected = (np.linalg.norm(position - goal, axis=1) <= 0.45).astype(np.float32)
    assert np.array_equal(data["rewards"], expected) and 0 < expected.sum() < len(expected)
    references = report["reference_returns"]
    assert references["expert"] > 10 * max(references["random"], 1.0)


def test_the_loader_knows_the_maze(maze_file):
    dataset = dwm.load_dataset("maze2d-umaze-local", str(maze_file), "unused", None)
    assert (dataset.task, dataset.eval_env) == ("maze2d-umaze", "PointMaze_UMaze-v3")
    assert dataset.observations.shape[1:] == (4,) and dataset.actions.shape[1:] == (2,)
    assert len(dataset.episode_ends) == int(h5py.File(maze_file)["timeouts"][()].sum())
    envs = dwm_td3bc.make_eval_envs(dataset.evaluation, 2)  # the evaluating scripts' copied block
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 4)  # the data's [x, y, vx, vy], not gymnasium-robotics' dict
    goal = envs.envs[0].unwrapped.goal  # D4RL's fixed goal, up to gymnasium-robotics' jitter
    assert np.abs(goal - np.array([-1.0, 1.0])).max() <= 0.25
    envs.close()
    assert dwm.D4RL_FILES["maze2d-umaze-v1"] == "maze2d/maze2d-umaze-sparse-v1.hdf5"


def to_d4rl_frame(rows: np.ndarray, cells=(5, 5)) -> np.ndarray:
    """[x, y, vx, vy] of the point mazes in D4RL's maze2d frame: the particle's offset from (1.2, 1.2),
    cell (row, col) centred at (row + 1, col + 1) (D4RL's maze_model.py)."""
    x, y, vx, vy = rows.T
    return np.stack([(cells[0] - 1) / 2 - 0.2 - y, x + (cells[1] - 1) / 2 - 0.2, -vy, vx], 1)


def test_d4rl_s_maze_file_loads_without_next_observations_in_the_point_maze_s_frame(
    maze_file, tmp_path
):
    with h5py.File(maze_file) as file:
        data = {key: file[key][()] for key in dwm.D4RL_KEYS}
    # D4RL's cell centres land on gymnasium-robotics' own centres of the same cells
    import gymnasium_robotics  # noqa: F401 (registers the mazes)

    maze = dwm.gym.make("PointMaze_UMaze-v3").unwrapped.maze
    cells = np.array([(1, 1), (1, 3), (3, 2), (2, 3)])
    centres = np.array([maze.cell_rowcol_to_xy(cell) for cell in cells])
    data["observations"][: len(cells), :2] = centres
    data["observations"][: len(cells), 2:] = [[1, 0], [0, 1], [-1, 0], [0, -1]]
    data["actions"][: len(cells)] = data["observations"][
        : len(cells), 2:
    ]  # force along the velocity
    d4rl_rows = to_d4rl_frame(data["observations"])
    assert np.allclose(d4rl_rows[: len(cells), :2], cells - 0.2)
    path = tmp_path / "maze2d-umaze-sparse-v1.hdf5"  # D4RL's file name
    with h5py.File(path, "w") as file:  # D4RL's keys: no next_observations
        file["observations"] = d4rl_rows
        file["actions"] = to_d4rl_frame(np.c_[np.zeros_like(data["actions"]), data["actions"]])[
            :, 2:
        ]
        for key in ("rewards", "terminals", "timeouts"):
            file[key] = data[key]
    dataset = dwm.load_dataset("maze2d-umaze-v1", str(path), "unused", None)
    keep = ~data["timeouts"].astype(bool)  # D4RL's qlearning_dataset drops them: no next row
    keep[-1] = False
    assert len(dataset.observations) == keep.sum() < len(data["observations"])
    assert np.allclose(dataset.observations, data["observations"][keep], atol=1e-5)
    assert np.allclose(dataset.actions, data["actions"][keep], atol=1e-6)
    assert np.allclose(dataset.next_observations, data["observations"][1:][keep[:-1]], atol=1e-5)
    assert np.array_equal(dataset.rewards, data["rewards"][keep])
    # an episode ends where a dropped row was, and the file's other episodes are all there
    assert len(dataset.episode_ends) == int(data["timeouts"].sum())
    assert dataset.evaluation["goal"] == (0.2, -0.2, 0.5)  # D4RL's: within 0.5 of the cell's index


def test_a_d4rl_maze_file_is_known_by_what_it_holds_whatever_its_name(maze_file, tmp_path):
    """D4RL's frame under a name of its own is still D4RL's frame and goal; a dense file (D4RL's
    maze2d-*-dense-v1 pay exp(-distance to the goal)) is refused, whatever its name; a file named as
    D4RL's that holds the point maze's own frame is refused."""
    d4rl_path, mine_path = (
        tmp_path / "maze2d-umaze-sparse-v1.hdf5",
        tmp_path / "maze2d-umaze-mine.hdf5",
    )
    data = write_d4rl_way(maze_file, d4rl_path)
    mine_path.write_bytes(d4rl_path.read_bytes())
    d4rl = dwm.load_dataset(None, str(d4rl_path), "unused", None)
    mine = dwm.load_dataset(None, str(mine_path), "unused", None)
    assert (d4rl.name, mine.name, mine.task) == (
        "maze2d-umaze-v1",
        "maze2d-umaze-mine",
        "maze2d-umaze",
    )
    keep = ~data["timeouts"].astype(bool)
    keep[-1] = False
    assert np.allclose(mine.observations, data["observations"][keep], atol=1e-5)  # mapped
    assert mine.evaluation == d4rl.evaluation and mine.evaluation["goal"] == (0.2, -0.2, 0.5)
    local = dwm.load_dataset(None, str(maze_file), "unused", None)  # the point maze's own frame
    assert np.array_equal(local.observations, h5py.File(maze_file)["observations"][()])
    assert "goal" not in local.evaluation  # FixedGoal's own: the goal cell's centre, within 0.45
    dense_path = tmp_path / "maze2d-umaze-dense-v1.hdf5"
    with h5py.File(mine_path, "r+") as file:
        distance = np.linalg.norm(file["observations"][:, :2] - [1.0, 1.0], axis=1)
        file["rewards"][...] = np.exp(-distance)
    dense_path.write_bytes(mine_path.read_bytes())
    for path in (mine_path, dense_path):
        result = run_script("dwm_td3bc.py", "--dataset-path", path, "--world-model", "none", *RL,
                            "--output-dir", tmp_path)  # fmt: skip
        message = f"error: {path} pays rewards other than 0 and 1: take D4RL's sparse maze2d file"
        assert result.returncode == 1 and result.stderr.strip() == message
    named = tmp_path / "local" / "maze2d-umaze-sparse-v1.hdf5"  # D4RL's name, not its frame
    named.parent.mkdir()
    named.write_bytes(maze_file.read_bytes())
    with pytest.raises(SystemExit, match=f"{named} does not hold D4RL's maze2d-umaze-v1"):
        dwm.load_dataset(None, str(named), "unused", None)


def test_each_load_and_a_reloaded_policy_are_evaluated_at_their_own_goal(maze_file, tmp_path):
    """The goal, its radius and the references belong to the loaded data (Dataset.evaluation), go
    into policy.pt and results.json, and are read from there: no load changes what another load, or
    a policy saved from it, is scored on (the README's recipe for loading a policy)."""
    d4rl_path = tmp_path / "maze2d-umaze-sparse-v1.hdf5"
    write_d4rl_way(maze_file, d4rl_path)
    result = run_script("dwm_td3bc.py", "--dataset-path", d4rl_path, "--world-model", "none", *RL,
                        "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    d4rl = dwm_td3bc.load_dataset(None, str(d4rl_path), "unused", None)
    local = dwm_td3bc.load_dataset(None, str(maze_file), "unused", None)  # the later load
    centre = np.array(json.loads(maze_file.with_suffix(".json").read_text())["evaluation_goal_xy"])
    (run_dir,) = tmp_path.glob("maze2d-umaze-v1__td3bc__1__*")
    policy = torch.load(run_dir / "policy.pt", weights_only=True)
    results = json.loads((run_dir / "results.json").read_text())
    assert policy["evaluation"] == d4rl.evaluation
    assert results["evaluation"]["goal"] == [0.2, -0.2, 0.5]
    for evaluation, goal, radius in ((d4rl.evaluation, centre + [0.2, -0.2], 0.5),
                                     (local.evaluation, centre, 0.45),
                                     (policy["evaluation"], centre + [0.2, -0.2], 0.5)):  # fmt: skip
        envs = dwm_td3bc.make_eval_envs(evaluation, 1)
        assert np.allclose(envs.envs[0].goal, goal) and envs.envs[0].radius == radius
        envs.close()
    actor = dwm_td3bc.Actor(len(policy["obs_mean"]), policy["act_dim"])
    actor.load_state_dict(policy["actor"])
    returns = dwm_td3bc.evaluate(actor, policy["evaluation"], 1, 1, policy["obs_mean"],
                                 policy["obs_std"])  # fmt: skip
    assert returns[0] == results["evaluations"][-1]["return_mean"]  # the run's own evaluation


@pytest.fixture(scope="module")
def maze_dwm(maze_file, tmp_path_factory) -> Path:
    """A tiny DWM of the maze file, trained by the real CLI; the file alone names its task."""
    output_dir = tmp_path_factory.mktemp("maze_dwm")
    result = run_script("train_dwm.py", "--dataset-path", maze_file, "--preset", "small",
                        "--num-iterations", "20", "--log-every", "10", "--output-dir", output_dir)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return output_dir / "dwm" / "maze2d-umaze-local.pt"


MAZE_RUNS = {
    "dwm_td3bc.py": ("--horizon", "3"),
    "dwm_iql.py": ("--world-model", "none"),
    "dwm_pql.py": ("--horizon", "3"),
    "onestep_mve.py": ("--model-iterations", "20", "--algo", "td3bc", "--horizon", "2"),
    "transformer_mve.py": ("--preset", "small", "--model-iterations", "5", "--warmup-steps", "2",
                           "--model-batch-size", "8", "--horizon", "2", "--algo", "iql"),
    "decision_diffuser.py": ("--preset", "small", "--sequence-length", "8"),
}  # fmt: skip


@pytest.mark.parametrize("script", list(MAZE_RUNS))
def test_every_script_runs_on_a_maze_file(maze_file, maze_dwm, tmp_path, script):
    # --dataset-path alone: the file's name says which maze it is (no --env, no --eval-env)
    checkpoint = ("--checkpoint", maze_dwm) if "--horizon" in MAZE_RUNS[script][:2] else ()
    result = run_script(script, "--dataset-path", maze_file, *RL, *MAZE_RUNS[script], *checkpoint,
                        "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 0, (script, result.stderr)
    (path,) = tmp_path.glob("*/results.json")
    evaluation = json.loads(path.read_text())["evaluations"][-1]
    # a 300-step episode of the maze, its sparse rewards counted (0 to 300 of them)
    assert 0 <= evaluation["return_mean"] <= 300, script
    assert np.isfinite(evaluation["normalized_mean"]), script


def write_d4rl_way(maze_file: Path, path: Path) -> dict:
    """The local stream written as D4RL's generate_maze2d_datasets.py writes its files: D4RL's frame
    and keys (no next_observations), and s not advanced after a done step, so the row after each
    timeout repeats the observation of the timeout's row."""
    with h5py.File(maze_file) as file:
        data = {key: file[key][()] for key in dwm.D4RL_KEYS}
    done = np.flatnonzero(data["timeouts"][:-1])
    data["observations"][done + 1] = data["observations"][done]
    with h5py.File(path, "w") as file:
        file["observations"] = to_d4rl_frame(data["observations"])
        file["actions"] = to_d4rl_frame(np.c_[np.zeros_like(data["actions"]), data["actions"]])[
            :, 2:
        ]
        for key in ("rewards", "terminals", "timeouts"):
            file[key] = data[key]
    return data


def test_a_d4rl_way_file_loads_with_its_episodes_and_iql_s_reward_scale(maze_file, tmp_path):
    import dwm_iql

    data = write_d4rl_way(maze_file, tmp_path / "maze2d-umaze-sparse-v1.hdf5")
    dataset = dwm.load_dataset("maze2d-umaze-v1", str(tmp_path / "maze2d-umaze-sparse-v1.hdf5"),
                               "unused", None)  # fmt: skip
    # by hand: an episode runs from the row after a timeout to the row before the next one (the
    # timeout's row is dropped: its next observation is lost); no seam shows where a row repeats
    segments = np.split(data["rewards"], np.flatnonzero(data["timeouts"]) + 1)
    kept = [segment[:-1] for segment in segments if len(segment) > 1]
    assert len(kept) >= 20 and np.array_equal(
        dataset.episode_ends, np.cumsum([len(k) for k in kept])
    )
    returns = [segment.sum() for segment in kept]
    scale = 1000.0 / (max(returns) - min(returns))
    assert math.isclose(dwm_iql.iql_reward_scale(dataset), scale, rel_tol=1e-6)


def test_a_policy_parked_where_the_data_pays_is_rewarded_at_every_step(maze_file, tmp_path):
    """The evaluation goal is fixed at the point the data's rewards are relabelled to: the goal
    cell's centre within 0.45 for a local build, D4RL's goal (the cell's index in D4RL's frame)
    within 0.5 for D4RL's files. A policy parked 0.4 from that point, on the side away from the
    cell's centre, is paid at every step of every episode."""
    report = json.loads(maze_file.with_suffix(".json").read_text())
    centre = np.array(report["evaluation_goal_xy"])
    write_d4rl_way(maze_file, tmp_path / "maze2d-umaze-sparse-v1.hdf5")
    for name, path in (("maze2d-umaze-local", maze_file),
                       ("maze2d-umaze-v1", tmp_path / "maze2d-umaze-sparse-v1.hdf5")):  # fmt: skip
        dataset = dwm_td3bc.load_dataset(name, str(path), "unused", None)  # with its goal
        if name == "maze2d-umaze-local":
            parked = centre + [0.4, 0.0]  # the build's rule: paid within 0.45 of the centre
            assert np.linalg.norm(parked - centre) <= report["goal_radius"]
        else:  # D4RL's relabelling rule, in D4RL's frame: paid within 0.5 of the cell's index
            parked = centre + [0.2, -0.2] + [0.4, 0.0]
            d4rl_xy = to_d4rl_frame(np.r_[parked, 0.0, 0.0][None])[0, :2]
            assert np.linalg.norm(d4rl_xy - np.array(dwm.TASKS["maze2d-umaze"]["goal_cell"])) <= 0.5
        envs = dwm_td3bc.make_eval_envs(dataset.evaluation, 10)
        obs, _ = envs.reset(seed=0)
        for env in envs.envs:
            env.unwrapped.point_env.set_state(parked, np.zeros(2))
        obs = np.array(
            [env.unwrapped.point_env.data.qpos.tolist() + [0.0, 0.0] for env in envs.envs]
        )
        for _ in range(300):  # a PD law holds the point mass where it was put
            obs, rewards, _, truncations, _ = envs.step(
                np.clip(10 * (parked - obs[:, :2]) - obs[:, 2:], -1, 1)
            )
            assert (rewards == 1.0).all(), name
        assert truncations.all()  # 300 steps, one whole episode
        envs.close()


def test_d4rl_s_maze_files_are_fetched_from_d4rl_s_maze2d_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(dwm, "D4RL_URL", "http://127.0.0.1:9/{file}")
    with pytest.raises(
        SystemExit,
        match="cannot download http://127.0.0.1:9/maze2d/maze2d-umaze"
        f"-sparse-v1.hdf5 .*; put the file at {tmp_path}/maze2d-umaze-sparse-v1.hdf5",
    ):
        dwm.load_dataset("maze2d-umaze-v1", None, str(tmp_path), None)
    assert list(tmp_path.iterdir()) == []  # no half-written file left behind


def write_d4rl_ant(path: Path, env_id: str) -> None:
    """D4RL's antmaze layout: the ant's qpos and qvel (29), 8 actions, no next_observations; written
    from 120 real steps of a gymnasium-robotics ant maze, in two episodes."""
    import gymnasium_robotics  # noqa: F401 (registers the mazes)

    env = dwm.gym.make(env_id, continuing_task=True)
    env.reset(seed=0)
    env.action_space.seed(0)
    ant, rows, actions, rewards = env.unwrapped.ant_env.unwrapped, [], [], []
    for _ in range(120):
        rows.append(np.concatenate([ant.data.qpos, ant.data.qvel]))
        actions.append(env.action_space.sample())
        rewards.append(env.step(actions[-1])[1])
    env.close()
    timeouts = np.zeros(120, bool)
    timeouts[[59, 119]] = True
    with h5py.File(path, "w") as file:
        file["observations"], file["actions"] = np.array(rows), np.array(actions)
        file["rewards"], file["terminals"], file["timeouts"] = (
            rewards,
            np.zeros(120, bool),
            timeouts,
        )


def test_d4rl_s_antmaze_file_trains_a_dwm_and_the_rl_scripts_say_what_is_missing(tmp_path):
    path = tmp_path / Path(dwm.D4RL_FILES["antmaze-umaze-v2"]).name
    write_d4rl_ant(path, "AntMaze_UMaze-v5")
    dataset = dwm.load_dataset("antmaze-umaze-v2", str(path), "unused", None)
    assert dataset.task == "antmaze-umaze" and dataset.observations.shape == (118, 29)
    assert np.array_equal(dataset.episode_ends, [59, 118])
    data = ("--env", "antmaze-umaze-v2", "--dataset-path", path)
    result = run_script("train_dwm.py", *data, "--preset", "small", "--num-iterations", "5",
                        "--log-every", "5", "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    result = run_script(
        "dwm_td3bc.py", *data, "--world-model", "none", *RL, "--output-dir", tmp_path
    )
    assert result.returncode == 1
    assert dataset.eval_env == ""  # D4RL's ant is not gymnasium's
    assert result.stderr.strip() == f"error: {dwm_td3bc.NO_ANTMAZE_ENV}"


def test_every_d4rl_antmaze_file_is_refused_evaluation_whatever_its_name(tmp_path):
    """D4RL's medium ant maze, under its own D4RL name or another: D4RL's ant, not gymnasium-robotics'
    AntMaze_Medium-v5 in its frame; the file's contents (no next_observations) say so."""
    for name in ("Ant_maze_big-maze_noisy_multistart_True_multigoal_True_sparse_fixed", "mine"):
        path = tmp_path / f"{name}.hdf5"
        write_d4rl_ant(path, "AntMaze_Medium-v5")
        dataset = dwm.load_dataset("antmaze-medium-diverse-v2", str(path), "unused", None)
        assert (dataset.task, dataset.eval_env) == ("antmaze-medium", "")
        result = run_script("dwm_td3bc.py", "--env", "antmaze-medium-diverse-v2", "--dataset-path",
                            path, "--world-model", "none", *RL, "--output-dir", tmp_path)  # fmt: skip
        assert result.returncode == 1
        assert result.stderr.strip() == f"error: {dwm_td3bc.NO_ANTMAZE_ENV}"


def test_making_the_evaluation_envs_prints_nothing():
    """gymnasium's v4 deprecation (v4 is D4RL's v2 data's env) and gymnasium-robotics' note on its Adroit
    envs are silenced where the envs are made; any other warning still shows."""
    code = (
        "import warnings; warnings.simplefilter('always'); import dwm_td3bc as d; "
        "d.make_eval_envs(d.TASKS['hopper'], 1).close(); "
        "d.make_eval_envs(d.TASKS['maze2d-umaze'], 1).close()"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=False
    )
    assert result.returncode == 0 and result.stderr == "", result.stderr
