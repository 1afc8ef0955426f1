"""benchmarks/action_response.py: the simulator replay it rests on, its slope on known numbers, and its CLI."""

import json

import gymnasium as gym
import h5py
import numpy as np
from conftest import run_script

from benchmarks import action_response


def test_replaying_the_recorded_states_reproduces_the_files_next_observations(hopper_file):
    with h5py.File(hopper_file, "r") as file:
        qpos, qvel = file["infos/qpos"][:50], file["infos/qvel"][:50]
        actions, next_obs = file["actions"][:50], file["next_observations"][:50]
    env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    replayed, _ = action_response.simulate_step(env, qpos, qvel, actions)
    np.testing.assert_allclose(replayed, next_obs, atol=1e-5)
    # another action from the same state gives another next state: the benchmark's "true change" is not zero
    other, _ = action_response.simulate_step(env, qpos, qvel, -actions)
    assert np.abs(other - next_obs).max() > 1e-3


def test_slope_and_correlation_on_known_changes():
    true_change = np.array([[1.0, -2.0], [0.5, 3.0]])
    np.testing.assert_allclose(
        action_response.slope_and_correlation(true_change, 0.5 * true_change), (0.5, 1.0)
    )
    # a model whose change does not follow the action's (here orthogonal to it): slope and correlation 0
    orthogonal = action_response.slope_and_correlation(
        np.array([1.0, -1, 2, -2]), np.array([1.0, 1, 2, 2])
    )
    np.testing.assert_allclose(orthogonal, (0.0, 0.0), atol=1e-12)


def test_the_cli_writes_one_row_per_checkpoint(hopper_file, dwm_checkpoint, tmp_path):
    output = tmp_path / "response.json"
    result = run_script(
        "benchmarks/action_response.py", "--dataset-path", hopper_file, "--checkpoints", dwm_checkpoint,
        "--pairs", "16", "--futures", "2", "--output", output,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(output.read_text())
    assert report["replay_error_std"] < 1e-3
    (row,) = report["rows"]
    assert row["iterations"] == 30 and row["true_change_rms"] > 0
    assert all(
        np.isfinite(row[key]) for key in ("state_slope", "state_correlation", "reward_slope")
    )


def test_a_file_without_simulator_states_is_refused(hopper_file, dwm_checkpoint, tmp_path):
    stripped = tmp_path / "hopper-tiny-v2.hdf5"
    with h5py.File(hopper_file, "r") as source, h5py.File(stripped, "w") as target:
        for key in (
            "observations",
            "actions",
            "rewards",
            "next_observations",
            "terminals",
            "timeouts",
        ):
            target.create_dataset(key, data=source[key][:])
    result = run_script(
        "benchmarks/action_response.py", "--dataset-path", stripped, "--checkpoints", dwm_checkpoint,
        "--output", tmp_path / "response.json",
    )  # fmt: skip
    assert result.returncode == 1
    assert (
        result.stderr.strip().splitlines()[-1].startswith("error: ")
        and "infos/qpos" in result.stderr
    )
