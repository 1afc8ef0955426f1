"""tools/build_dataset.py: D4RL-format splits from a real (tiny) SAC run, checked against the simulator; --resume."""

import itertools
import json
import sys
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
    assert np.isclose(
        report["normalized_score"], dwm.normalized_score(dwm.TASKS["hopper"], np.mean(returns))
    )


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
    assert np.isclose(
        dwm.normalized_score(dwm.TASKS["hopper"], np.mean(returns)), report["normalized_score"]
    )
    assert path.stat().st_size < 8 * 2**20


ANT_TINY = ("--env", "AntMaze_UMaze-v5", "--learning-starts", "100", "--eval-every", "200",
            "--eval-episodes", "1", "--checkpoint-every", "200", "--log-every", "200",
            "--batch-size", "32", "--maze-size", "1500", "--reference-episodes", "1", "--seed", "2")  # fmt: skip


def test_the_goal_reaching_ant_is_paid_for_its_progress_and_its_goal_moves_on():
    sys.path.insert(0, str(ROOT / "tools"))
    import build_dataset as builder  # registers GoalReachingAnt-v0

    env = gym.make("GoalReachingAnt-v0")
    obs, _ = env.reset(seed=0)
    ant = env.unwrapped
    assert obs.shape == (29,) and np.allclose(obs[27:], ant.goal - ant.data.qpos[:2])
    assert 1.0 <= np.linalg.norm(obs[27:]) <= builder.ANT_GOAL_DISTANCE
    before = np.linalg.norm(ant.goal - ant.data.qpos[:2])
    obs, reward, _, _, info = env.step(np.zeros(8))
    after = np.linalg.norm(ant.goal - ant.data.qpos[:2])
    progress = builder.ANT_PROGRESS_WEIGHT * (before - after) / ant.dt
    assert reward == pytest.approx(progress + info["reward_survive"] + info["reward_ctrl"])
    goal = ant.goal.copy()
    qpos = ant.data.qpos.copy()
    qpos[:2] = goal  # set down at its goal: the next step draws a new one
    ant.set_state(qpos, ant.data.qvel)
    obs, _, _, _, _ = env.step(np.zeros(8))
    assert not np.allclose(ant.goal, goal) and np.allclose(obs[27:], ant.goal - ant.data.qpos[:2])
    env.close()


def test_the_ant_maze_build_is_d4rl_s_layout_and_starts_where_the_evaluation_does(tmp_path):
    import dwm_td3bc

    result = run_script(SCRIPT, "--output-dir", tmp_path, *ANT_TINY, "--sac-steps", "400",
                        "--medium-target", "0")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "medium target 0.0 reached at SAC step 200" in result.stdout
    path = tmp_path / "antmaze-umaze-local.hdf5"
    with h5py.File(path) as file:
        data = {key: file[key][()] for key in (*D4RL_DTYPES, "infos/qpos", "infos/qvel")}
    assert data["observations"].shape == (1500, 29) and data["actions"].shape == (1500, 8)
    # D4RL's 29: qpos (x, y first) then qvel
    assert np.array_equal(data["observations"], np.c_[data["infos/qpos"], data["infos/qvel"]])
    assert np.flatnonzero(data["timeouts"]).tolist() == [699, 1399, 1499]  # 700-step episodes
    assert not data["terminals"].any()
    distance = np.linalg.norm(data["next_observations"][:, :2] - [-4.0, 4.0], axis=1)
    assert np.array_equal(data["rewards"], (distance <= 0.45).astype(np.float32))
    # the data's first episode starts where the scripts' evaluation of the ant maze starts
    envs = dwm_td3bc.make_eval_envs(dwm_td3bc.TASKS["antmaze-umaze"], 1)
    assert np.allclose(envs.reset(seed=2)[0][0], data["observations"][0], atol=1e-6)
    envs.close()
    dataset = dwm.load_dataset(None, str(path), "unused", None)  # the file's name: its task
    assert (dataset.task, dataset.eval_env) == ("antmaze-umaze", "AntMaze_UMaze-v5")
    report = json.loads(path.with_suffix(".json").read_text())
    assert set(report["success_rate"]) == {"episodes", "random", "controller"}
    assert report["sac"]["evaluations"][0][:2] == [200, 0.0]


def test_the_ant_s_time_box_records_its_success_rate_and_says_it_stopped(tmp_path):
    result = run_script(SCRIPT, "--output-dir", tmp_path, *ANT_TINY, "--sac-steps", "400")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith(
        "error: the medium target 0.7 was never reached in 400 SAC steps"
    )
    record = json.loads((tmp_path / "antmaze-umaze-local.sac.json").read_text())
    assert [row[:2] for row in record["evaluations"]] == [[200, 0.0], [400, 0.0]]
    assert not (tmp_path / "antmaze-umaze-local.hdf5").exists()
