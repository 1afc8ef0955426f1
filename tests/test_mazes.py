"""The sparse-reward mazes: tools/build_dataset.py's maze2d recipe on a tiny real build, and every
script end to end on the file it writes."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import run_script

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
    envs = dwm.make_eval_envs(dataset.eval_env, 2)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 4)  # the data's [x, y, vx, vy], not gymnasium-robotics' dict
    goal = envs.envs[0].unwrapped.goal  # D4RL's fixed goal, up to gymnasium-robotics' jitter
    assert np.abs(goal - np.array([-1.0, 1.0])).max() <= 0.25
    envs.close()
    assert dwm.D4RL_FILES["maze2d-umaze-v1"] == "maze2d/maze2d-umaze-sparse-v1.hdf5"


def test_every_script_runs_on_a_maze_file(maze_file, tmp_path):
    data = ("--dataset-path", maze_file, "--env", "maze2d-umaze-local")
    result = run_script("train_dwm.py", *data, "--preset", "small", "--num-iterations", "20",
                        "--log-every", "10", "--output-dir", tmp_path / "dwm")  # fmt: skip
    assert result.returncode == 0, result.stderr
    checkpoint = tmp_path / "dwm" / "dwm" / "maze2d-umaze-local.pt"
    runs = {
        "dwm_td3bc.py": ("--checkpoint", checkpoint, "--horizon", "3"),
        "dwm_iql.py": ("--world-model", "none"),
        "dwm_pql.py": ("--checkpoint", checkpoint, "--horizon", "3"),
        "onestep_mve.py": ("--model-iterations", "20", "--algo", "td3bc", "--horizon", "2"),
        "transformer_mve.py": ("--preset", "small", "--model-iterations", "5", "--warmup-steps", "2",
                               "--model-batch-size", "8", "--horizon", "2", "--algo", "iql"),
        "decision_diffuser.py": ("--preset", "small", "--sequence-length", "8"),
    }  # fmt: skip
    for script, flags in runs.items():
        output_dir = tmp_path / script
        result = run_script(script, *data, *RL, *flags, "--output-dir", output_dir)
        assert result.returncode == 0, (script, result.stderr)
        (path,) = output_dir.glob("*/results.json")
        evaluation = json.loads(path.read_text())["evaluations"][-1]
        # a 300-step episode of the maze, its sparse rewards counted (0 to 300 of them)
        assert 0 <= evaluation["return_mean"] <= 300, script
        assert np.isfinite(evaluation["normalized_mean"]), script


def test_d4rl_s_maze_files_are_fetched_from_d4rl_s_maze2d_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(dwm, "D4RL_URL", "http://127.0.0.1:9/{file}")
    with pytest.raises(
        SystemExit,
        match="could not download http://127.0.0.1:9/maze2d/maze2d-umaze"
        f"-sparse-v1.hdf5 .*; put the file at {tmp_path}/maze2d-umaze-sparse-v1.hdf5",
    ):
        dwm.load_dataset("maze2d-umaze-v1", None, str(tmp_path), None)
    assert list(tmp_path.iterdir()) == []  # no half-written file left behind
