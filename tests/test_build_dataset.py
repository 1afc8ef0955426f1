"""tools/build_dataset.py: D4RL-format splits from a real (tiny) SAC run, checked against the simulator; --resume."""

import itertools
import json
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from conftest import ROOT, run_script

import train_dwm as dwm

SCRIPT = "tools/build_dataset.py"
TIME_LIMIT = 40  # short episodes, so that the tiny run has timeouts as well as terminals
TINY = (
    "--learning-starts", "400", "--eval-every", "400", "--eval-episodes", "1", "--checkpoint-every", "300",
    "--log-every", "400", "--max-episode-steps", str(TIME_LIMIT), "--medium-target", "1", "--batch-size", "64",
    "--random-size", "500", "--medium-size", "500", "--expert-size", "400", "--seed", "3",
)  # fmt: skip
SPLITS = ("random", "medium", "medium-replay", "medium-expert", "expert")
D4RL_DTYPES = {"observations": np.float32, "actions": np.float32, "next_observations": np.float32,
               "rewards": np.float32, "terminals": np.bool_, "timeouts": np.bool_}  # fmt: skip


def build(output_dir: Path, *args: str):
    result = run_script(SCRIPT, "--output-dir", output_dir, *TINY, *args)
    assert result.returncode == 0, result.stderr
    return result


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """One uninterrupted tiny build of every split: 1200 SAC steps, the medium snapshot at the first evaluation."""
    output_dir = tmp_path_factory.mktemp("build")
    result = build(output_dir, "--sac-steps", "1200")
    assert "medium target 1.0 reached at SAC step 400" in result.stdout
    assert "steps/s" in result.stdout and "last evaluation return" in result.stdout
    return output_dir


def read_file(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as file:
        for key, dtype in D4RL_DTYPES.items():
            assert file[key].dtype == dtype, key
        return {key: file[key][()] for key in (*D4RL_DTYPES, "infos/qpos", "infos/qvel")}


def episodes(data: dict[str, np.ndarray]) -> list[tuple[int, int]]:
    """(begin, end) of every episode, the last one possibly cut by the file's size."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    n = len(data["rewards"])
    bounds = [0, *ends.tolist()] + ([n] if len(ends) == 0 or ends[-1] != n else [])
    return list(itertools.pairwise(bounds))


@pytest.mark.parametrize("split", SPLITS)
def test_splits_load_and_match_the_simulator(built, split):
    path = built / f"hopper-{split}-local.hdf5"
    dataset = dwm.load_dataset("hopper-medium-v2", str(path), "unused", "Hopper-v4")
    data = read_file(path)
    report = json.loads(path.with_suffix(".json").read_text())
    n = len(data["rewards"])
    assert dataset.observations.shape == (n, 11) and dataset.actions.shape == (n, 3)
    assert report["transitions"] == n and report["split"] == split and report["seed"] == 3
    assert report["sac_steps_total"] == 1200  # the random split is written before the snapshot
    assert report["sac_steps_at_snapshot"] == (None if split == "random" else 400)
    # the sizes asked for; medium-replay is the buffer up to the snapshot at SAC step 400, medium-expert the medium
    # rollouts up to their last episode end (at most 500), then the 400 expert ones
    medium_part = report.get("medium_transitions", 0)
    sizes = {
        "random": 500,
        "medium": 500,
        "expert": 400,
        "medium-replay": 400,
        "medium-expert": medium_part + 400,
    }
    assert n == sizes[split] and (split != "medium-expert" or 0 < medium_part <= 500)
    assert not np.any(data["terminals"] & data["timeouts"])

    # re-simulate every transition from the simulator state stored with it (D4RL's infos/qpos, infos/qvel)
    env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    for i in range(n):
        env.set_state(data["infos/qpos"][i], data["infos/qvel"][i])
        assert np.allclose(env._get_obs(), data["observations"][i], atol=1e-6)
        next_obs, reward, terminated, _, _ = env.step(data["actions"][i])
        assert np.allclose(next_obs, data["next_observations"][i], atol=1e-4), i
        assert np.isclose(reward, data["rewards"][i], atol=1e-4), i
        assert terminated == data["terminals"][i], (
            i
        )  # the env's own termination, e.g. the hopper fell
    env.close()

    complete = 0
    for begin, end in episodes(data):
        # inside an episode the next observation is the following observation; each episode starts at a reset
        assert np.array_equal(
            data["next_observations"][begin : end - 1], data["observations"][begin + 1 : end]
        )
        assert np.abs(data["infos/qpos"][begin] - env.init_qpos).max() <= 5e-3 + 1e-9
        length, terminal, timeout = (
            end - begin,
            data["terminals"][end - 1],
            data["timeouts"][end - 1],
        )
        assert length <= TIME_LIMIT
        assert timeout == (
            length == TIME_LIMIT and not terminal
        )  # timeouts fall on the time limit, and only there
        complete += bool(terminal or timeout)
    assert report["episodes"] == complete
    assert (
        report["terminals"] == data["terminals"].sum()
        and report["timeouts"] == data["timeouts"].sum()
    )
    returns = [data["rewards"][b:e].sum(dtype=np.float64) for b, e in episodes(data)[:complete]]
    assert np.isclose(report["return_mean"], np.mean(returns))
    assert np.isclose(report["normalized_score"], dwm.normalized_score("hopper", np.mean(returns)))


def test_medium_expert_is_medium_then_expert(built):
    medium, joined, expert = (
        read_file(built / f"hopper-{split}-local.hdf5")
        for split in ("medium", "medium-expert", "expert")
    )
    report = json.loads((built / "hopper-medium-expert-local.json").read_text())
    cut = report["medium_transitions"]
    assert (
        joined["terminals"].any() and joined["timeouts"].any()
    )  # both kinds of episode end are exercised
    assert (
        medium["terminals"][cut - 1] or medium["timeouts"][cut - 1]
    )  # the medium part ends at an episode end
    for key in D4RL_DTYPES:
        assert np.array_equal(joined[key][:cut], medium[key][:cut]) and np.array_equal(
            joined[key][cut:], expert[key]
        )
    replay = json.loads((built / "hopper-medium-replay-local.json").read_text())
    assert replay["transitions"] == 400  # the whole replay buffer up to the snapshot


def test_resume_continues_the_run(built, tmp_path):
    first = build(tmp_path, "--sac-steps", "600")
    assert "resuming" not in first.stdout
    interrupted = torch.load(tmp_path / "hopper-local.checkpoint.pt", weights_only=True)
    assert interrupted["step"] == 600
    resumed = build(tmp_path, "--sac-steps", "1200", "--resume")
    assert "resuming from SAC step 600" in resumed.stdout and "step 800/1200" in resumed.stdout
    assert "step 400/1200" not in resumed.stdout  # it did not start over
    state = torch.load(tmp_path / "hopper-local.checkpoint.pt", weights_only=True)
    uninterrupted = torch.load(built / "hopper-local.checkpoint.pt", weights_only=True)
    assert state["step"] == 1200 and state["medium"]["step"] == 400
    for key, column in state["buffer"].items():
        assert torch.equal(column[:600], interrupted["buffer"][key])
        assert torch.equal(
            column, uninterrupted["buffer"][key]
        )  # the same run as without the interruption
    for split in ("expert", "medium"):
        assert all(
            np.array_equal(a, b)
            for a, b in zip(read_file(tmp_path / f"hopper-{split}-local.hdf5").values(),
                            read_file(built / f"hopper-{split}-local.hdf5").values())
        )  # fmt: skip


def test_unreached_target_and_bad_input_are_one_line_errors(tmp_path):
    never = (
        "--sac-steps",
        "200",
        "--learning-starts",
        "200",
        "--eval-every",
        "200",
        "--medium-target",
        "1e9",
    )
    result = run_script(SCRIPT, "--output-dir", tmp_path, *TINY, *never)
    last_line = result.stderr.strip().splitlines()[-1]
    assert (
        result.returncode != 0
        and last_line.startswith("error: the medium target")
        and "--sac-steps" in last_line
    )
    assert (tmp_path / "hopper-expert-local.hdf5").exists() and (
        tmp_path / "hopper-random-local.hdf5"
    ).exists()
    assert not (tmp_path / "hopper-medium-local.hdf5").exists()
    for args in (["--env", "CartPole-v1"], ["--resume", "--output-dir", tmp_path / "empty"]):
        result = run_script(SCRIPT, *args)
        assert result.returncode != 0 and "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines()[-1].startswith("error: ")


def test_shipped_file_matches_its_report():
    path = ROOT / "data" / "hopper-medium-local.hdf5"
    report = json.loads(path.with_suffix(".json").read_text())
    dataset = dwm.load_dataset("hopper-medium-v2", str(path), "unused", "Hopper-v4")
    data = read_file(path)
    assert len(dataset.rewards) == report["transitions"] and report["env"] == "Hopper-v4"
    complete = [
        (b, e) for b, e in episodes(data) if data["terminals"][e - 1] or data["timeouts"][e - 1]
    ]
    returns = [data["rewards"][b:e].sum(dtype=np.float64) for b, e in complete]
    assert len(returns) == report["episodes"]
    assert np.isclose(np.mean(returns), report["return_mean"]) and np.isclose(
        np.std(returns), report["return_std"]
    )
    assert np.isclose(dwm.normalized_score("hopper", np.mean(returns)), report["normalized_score"])
    assert path.stat().st_size < 8 * 2**20
