"""Minari datasets by their id (--env mujoco/hopper/..., D4RL/antmaze/...): small ones made here by
minari.DataCollector from real Hopper-v5, PointMaze_UMaze-v3 and AntMaze_UMaze-v5 steps in a
temporary MINARI_DATASETS_PATH (no network), read by the loader and run end to end through
train_dwm.py and the RL scripts."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch
from conftest import ROOT, run_script

import train_dwm as dwm

REFERENCES = {"ref_min_score": -5.0, "ref_max_score": 1005.0}  # not D4RL's hopper -20.27 / 3234.3


def collect(dataset_id: str, env: gym.Env, seed: int, **metadata) -> dict:
    """Six episodes of 40 steps at most through DataCollector: uniform random actions (hopper falls,
    a terminal) and small ones (it stays up until reset cuts the episode); the steps as taken."""
    collector, rng = minari.DataCollector(env), np.random.default_rng(seed)
    steps, ends = [], []
    for episode in range(6):
        obs, _ = collector.reset(seed=seed + episode)
        scale = 1.0 if episode % 2 == 0 else 0.05
        for _ in range(40):
            action = (scale * rng.uniform(-1, 1, env.action_space.shape)).astype(np.float32)
            next_obs, reward, terminated, _, _ = collector.step(action)
            steps.append((obs, action, reward, next_obs, terminated))
            obs = next_obs
            if terminated:
                break
        ends.append(len(steps))
    with warnings.catch_warnings():  # Minari asks for an author, a code permalink, ...
        warnings.simplefilter("ignore")
        collector.create_dataset(dataset_id=dataset_id, algorithm_name="random", **metadata)
    collector.close()
    keys = ("observations", "actions", "rewards", "next_observations", "terminals")
    return {key: np.array(column) for key, column in zip(keys, zip(*steps))} | {"ends": ends}


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory) -> tuple[Path, dict]:
    """mujoco/hopper/test-v0 (reference scores in its metadata, an eval env named) and
    mujoco/hopper/norefs-v0 (neither), in a Minari root of their own."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        steps = collect("mujoco/hopper/test-v0", gym.make("Hopper-v5"), 0, eval_env="Hopper-v5",
                        **REFERENCES)  # fmt: skip
        collect("mujoco/hopper/norefs-v0", gym.make("Hopper-v5"), 10)
    return root, steps


@pytest.fixture(autouse=True)
def offline(minari_root, monkeypatch):
    """Minari looks only in the test's root, and the hub is never asked (the network is off)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root[0]))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def test_the_loader_gives_the_collected_transitions_and_episodes(minari_root):
    steps = minari_root[1]
    # some episodes end in a terminal, some are cut
    assert steps["terminals"].any() and not steps["terminals"][np.array(steps["ends"]) - 1].all()
    dataset = dwm.load_dataset("mujoco/hopper/test-v0", None, "unused", None)
    assert (dataset.name, dataset.task, dataset.eval_env) == (
        "mujoco-hopper-test-v0", "hopper", "Hopper-v5"  # evaluated on the env of the data, not v4
    )  # fmt: skip
    for key in ("observations", "actions", "rewards", "next_observations"):
        assert getattr(dataset, key).dtype == np.float32
        assert np.array_equal(getattr(dataset, key), steps[key].astype(np.float32)), key
    assert np.array_equal(dataset.terminals, steps["terminals"])
    assert dataset.episode_ends.tolist() == steps["ends"]
    assert dataset.flags == "--env mujoco/hopper/test-v0"


def test_the_metadata_references_normalize_and_their_absence_is_said(capsys):
    dataset = dwm.load_dataset("mujoco/hopper/test-v0", None, "unused", None)
    assert "note:" not in capsys.readouterr().out
    assert dwm.normalized_score(dataset.evaluation, -5.0) == 0.0
    assert dwm.normalized_score(dataset.evaluation, 500.0) == 50.0
    norefs = dwm.load_dataset("mujoco/hopper/norefs-v0", None, "unused", None)
    note = capsys.readouterr().out
    assert note.startswith("note: mujoco/hopper/norefs-v0 has no ref_min_score, ref_max_score")
    assert np.isnan(dwm.normalized_score(norefs.evaluation, 500.0))  # raw returns only
    # each load keeps its own references; D4RL's stay D4RL's
    assert dwm.normalized_score(dataset.evaluation, 500.0) == 50.0
    assert dwm.TASKS["hopper"]["random"] == -20.272305


def test_train_dwm_and_dwm_td3bc_end_to_end(tmp_path):
    data = ("--env", "mujoco/hopper/test-v0", "--output-dir", tmp_path, "--log-every", "10")
    result = run_script("train_dwm.py", *data, "--preset", "small", "--num-iterations", "20")
    assert result.returncode == 0, result.stderr
    config = torch.load(tmp_path / "dwm" / "mujoco-hopper-test-v0.pt", weights_only=True)["config"]
    assert config["eval_env"] == "Hopper-v5" and config["task"] == "hopper"
    result = run_script(
        "dwm_td3bc.py", *data, "--num-iterations", "20", "--eval-every", "20", "--batch-size", "16",
        "--futures-per-pair", "1", "--eval-episodes", "1",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (results_path,) = tmp_path.glob("mujoco-hopper-test-v0__dwm_td3bc__*/results.json")
    results = json.loads(results_path.read_text())
    assert results["algorithm"] == "DWM-TD3BC" and results["dataset"] == "mujoco-hopper-test-v0"
    (evaluation,) = results["evaluations"]
    score = 100 * (evaluation["return_mean"] + 5) / 1010  # the metadata's references
    assert evaluation["normalized_mean"] == pytest.approx(score)
    policy = torch.load(results_path.parent / "policy.pt", weights_only=False)
    assert results["evaluation"]["random"] == -5.0  # results.json says what scored it
    assert policy["evaluation"]["eval_env"] == "Hopper-v5"
    assert (policy["evaluation"]["random"], policy["evaluation"]["expert"]) == (-5.0, 1005.0)


def test_an_unknown_id_without_network_is_one_line(tmp_path):
    unknown = ("--env", "mujoco/hopper/nowhere-v0", "--output-dir", tmp_path)
    result = run_script("dwm_td3bc.py", *unknown)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: cannot load Minari 'mujoco/hopper/nowhere-v0' (")
    assert "\n" not in result.stderr.strip()


def test_sets_it_cannot_evaluate_are_refused(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collect("mujoco/hopper/settings-v0", gym.make("Hopper-v5", ctrl_cost_weight=0.1), 0)
    with pytest.raises(SystemExit, match="^error: .*settings-v0 was made on Hopper-v5 with sett"):
        dwm.load_dataset("mujoco/hopper/settings-v0", None, "unused", None)
    collect("mujoco/ant/test-v0", gym.make("Ant-v5"), 0)
    with pytest.raises(SystemExit, match="^error: mujoco/ant/test-v0 is data of Ant-v5: none of"):
        dwm.load_dataset("mujoco/ant/test-v0", None, "unused", None)


def test_minari_is_needed_only_for_a_minari_id(hopper_file, monkeypatch):
    load = f"train_dwm.load_dataset('x', {str(hopper_file)!r}, '', 'Hopper-v4')"
    code = f"import sys, train_dwm; {load}; assert 'minari' not in sys.modules"
    command = [sys.executable, "-c", code]
    result = subprocess.run(command, check=False, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    find_spec = dwm.importlib.util.find_spec
    monkeypatch.setattr(
        dwm.importlib.util, "find_spec", lambda name: None if name == "minari" else find_spec(name)
    )
    with pytest.raises(SystemExit, match="^error: mujoco/hopper/test-v0 is a Minari id; it needs"):
        dwm.load_dataset("mujoco/hopper/test-v0", None, "unused", None)


# Minari's D4RL regenerations: the ant's umaze data map (reset cell (3, 1), goal (1, 1)), and the
# evaluation map its metadata names, mirrored (Minari issue #304), which the scripts do not use
U, G, R = [1, 1, 1, 1, 1], "g", "r"  # U: a row of walls
ANT_DATA_MAP = [U, [1, G, 0, 0, 1], [1, 1, 1, 0, 1], [1, R, 0, 0, 1], U]
ANT_EVAL_MAP = [U, [1, 0, 0, R, 1], [1, 0, 1, 1, 1], [1, 0, 0, G, 1], U]
POINT_EVAL_MAP = [
    U,
    [1, G, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    U,
]  # Minari's: no reset cell
MAZE_REFERENCES = {"ref_min_score": 10.0, "ref_max_score": 210.0}  # returns of episodes that go on


def collect_maze(dataset_id: str, env_id: str, seed: int, eval_map: list, **kwargs):
    """Three episodes of 40 random steps of a maze (dictionary observations) made as Minari makes
    D4RL's (a continuing task), with the simulator's state before each step: qpos, qvel."""
    make = {"continuing_task": True, "max_episode_steps": 40} | kwargs
    env = gym.make(env_id, **make)
    collector, states = minari.DataCollector(env), []
    simulator = env.unwrapped.ant_env if "Ant" in env_id else env.unwrapped.point_env
    env.action_space.seed(seed)
    for episode in range(3):
        collector.reset(seed=seed + episode)
        truncated = False
        while not truncated:
            states.append(
                np.concatenate([simulator.unwrapped.data.qpos, simulator.unwrapped.data.qvel])
            )
            truncated = collector.step(env.action_space.sample())[3]
    eval_env = gym.make(env_id, **(make | {"maze_map": eval_map, "reset_target": False})).spec
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collector.create_dataset(dataset_id=dataset_id, algorithm_name="random", eval_env=eval_env,
                                 **MAZE_REFERENCES)  # fmt: skip
    collector.close()
    return np.array(states)


@pytest.fixture(scope="module")
def mazes(minari_root) -> dict:
    """D4RL/pointmaze/test-v0 (goals drawn anew, as Minari's pointmaze data) and D4RL/antmaze/test-v0
    (Minari's antmaze recipe: its data map, the goal kept, v4's 27 numbers), with their states."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(minari_root[0]))
        point = collect_maze("D4RL/pointmaze/test-v0", "PointMaze_UMaze-v3", 0, POINT_EVAL_MAP,
                             reset_target=True)  # fmt: skip
        ant = collect_maze("D4RL/antmaze/test-v0", "AntMaze_UMaze-v5", 20, ANT_EVAL_MAP,
                           maze_map=ANT_DATA_MAP, reset_target=False,
                           include_cfrc_ext_in_observation=False)  # fmt: skip
    return {"point": point, "ant": ant}


def test_a_maze_s_dictionary_observations_load_in_d4rl_s_layout(mazes):
    point = dwm.load_dataset("D4RL/pointmaze/test-v0", None, "unused", None)
    assert (point.task, point.eval_env) == ("maze2d-umaze", "PointMaze_UMaze-v3")
    inner = np.delete(np.arange(120), [39, 79, 119])  # an episode's last next state is not kept
    # [x, y, vx, vy]: the point's qpos and qvel
    assert np.allclose(point.observations, mazes["point"], atol=1e-6)
    assert np.allclose(point.next_observations[inner], mazes["point"][inner + 1], atol=1e-6)
    assert point.episode_ends.tolist() == [40, 80, 120] and not point.terminals.any()
    assert dwm.normalized_score(point.evaluation, 110.0) == 50.0  # the metadata's references
    ant = dwm.load_dataset("D4RL/antmaze/test-v0", None, "unused", None)
    assert (ant.task, ant.eval_env) == ("antmaze-umaze", "AntMaze_UMaze-v5")
    # D4RL's 29: the ant's qpos (x, y first) and qvel, as D4RL's antmaze files hold them
    assert ant.observations.shape == (120, 29)
    assert np.allclose(ant.observations, mazes["ant"], atol=1e-6)
    assert np.allclose(ant.next_observations[inner], mazes["ant"][inner + 1], atol=1e-6)
    assert ant.episode_ends.tolist() == [40, 80, 120] and not ant.terminals.any()
    # the success rate, not the metadata's references (returns of episodes that go on)
    assert dwm.normalized_score(ant.evaluation, 1.0) == 100.0
    assert dwm.normalized_score(ant.evaluation, 0.0) == 0.0


def test_the_ant_is_evaluated_from_the_data_s_start_and_stops_with_1_at_the_goal(mazes):
    import dwm_td3bc

    ant = dwm.load_dataset("D4RL/antmaze/test-v0", None, "unused", None)
    envs = dwm_td3bc.make_eval_envs(ant.evaluation, 1)
    # the data's maze, not its metadata's mirrored one: reset with the seed of the data's second
    # episode, the env starts where that episode starts, in the data's layout
    observation, _ = envs.reset(seed=21)
    assert np.allclose(observation[0], ant.observations[40], atol=1e-6)
    simulator = envs.envs[0].unwrapped.ant_env.unwrapped
    assert np.allclose(envs.envs[0].goal, [-4.0, 4.0])  # cell (1, 1): the goal fixed, no jitter
    _, rewards, terminations, _, _ = envs.step(np.zeros((1, 8)))
    assert rewards[0] == 0.0 and not terminations[0]
    qpos = simulator.data.qpos.copy()
    qpos[:2] = envs.envs[0].goal + 0.1  # the ant set down at the goal
    simulator.set_state(qpos, np.zeros_like(simulator.data.qvel))
    _, rewards, terminations, _, _ = envs.step(np.zeros((1, 8)))
    assert rewards[0] == 1.0 and terminations[0]  # the episode's return is 1: a success
    envs.close()


MAZE_IDS = {"point": "D4RL/pointmaze/test-v0", "ant": "D4RL/antmaze/test-v0"}


@pytest.fixture(scope="module")
def maze_dwms(mazes, minari_root, tmp_path_factory) -> dict:
    """A tiny DWM of each maze set, trained by the real CLI on the Minari id."""
    output_dir, checkpoints = tmp_path_factory.mktemp("maze_dwms"), {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(minari_root[0]))
        patch.setenv("HF_HUB_OFFLINE", "1")
        for maze, dataset_id in MAZE_IDS.items():
            result = run_script("train_dwm.py", "--env", dataset_id, "--preset", "small",
                                "--num-iterations", "20", "--log-every", "10", "--output-dir",
                                output_dir)  # fmt: skip
            assert result.returncode == 0, result.stderr
            checkpoints[maze] = output_dir / "dwm" / f"{dataset_id.replace('/', '-')}.pt"
    config = torch.load(checkpoints["ant"], weights_only=True)["config"]
    assert (config["task"], config["eval_env"]) == ("antmaze-umaze", "AntMaze_UMaze-v5")
    return checkpoints


MAZE_RUNS = {
    "dwm_td3bc.py": ("--horizon", "3"),
    "dwm_iql.py": ("--horizon", "3"),
    "dwm_pql.py": ("--horizon", "3"),
    "dwm_iql_relabel.py": ("--horizon", "3", "--finetune-batch-size", "8"),
    "onestep_mve.py": ("--model-iterations", "20", "--algo", "td3bc", "--horizon", "2"),
    "transformer_mve.py": ("--preset", "small", "--model-iterations", "5", "--warmup-steps", "2",
                           "--model-batch-size", "8", "--horizon", "2", "--algo", "iql"),
    "decision_diffuser.py": ("--preset", "small", "--sequence-length", "8"),
    "data_augmentation.py": ("--preset", "small", "--model-iterations", "20", "--synthetic-size",
                             "64"),
}  # fmt: skip


# Every script on the ant maze: a task scored by success, not return, which each script meets in its own
# code (Decision Diffuser acts by its plans, the Transformer asks for --rtg); the point maze's scoring (the
# metadata's references) is the copied blocks' alone, shown by one script.
@pytest.mark.parametrize(
    ("script", "maze"), [(script, "ant") for script in MAZE_RUNS] + [("dwm_td3bc.py", "point")]
)
def test_every_rl_script_runs_on_minari_s_mazes(maze_dwms, tmp_path, script, maze):
    checkpoint = ("--checkpoint", maze_dwms[maze]) if script.startswith("dwm_") else ()
    target = ("--rtg", "0.5") if (script, maze) == ("transformer_mve.py", "ant") else ()
    result = run_script(script, "--env", MAZE_IDS[maze], "--num-iterations", "20", "--eval-every",
                        "20", "--eval-episodes", "2", "--log-every", "10", "--batch-size", "16",
                        *MAZE_RUNS[script], *checkpoint, *target, "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 0, (script, result.stderr)
    (path,) = tmp_path.glob("D4RL-*-test-v0__*/results.json")
    (evaluation,) = json.loads(path.read_text())["evaluations"]
    if maze == "ant":  # two episodes of AntMaze_UMaze-v5, each 1 if it reached the goal
        assert evaluation["return_mean"] in (0.0, 0.5, 1.0), script
        assert evaluation["normalized_mean"] == 100 * evaluation["return_mean"], script
    else:  # 300-step episodes of PointMaze_UMaze-v3, normalized by the metadata's references
        assert 0 <= evaluation["return_mean"] <= 300, script
        score = 100 * (evaluation["return_mean"] - 10) / 200
        assert evaluation["normalized_mean"] == pytest.approx(score), script


def test_the_transformer_asks_for_its_target_return_on_antmaze(mazes, tmp_path):
    """antmaze's reference is a success rate (1.0): over the RTG scale (100) it is no return to
    condition the Transformer on. Asked for before any training."""
    result = run_script("transformer_mve.py", "--env", MAZE_IDS["ant"], *MAZE_RUNS["transformer_mve.py"],
                        "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 1
    expected = "error: antmaze scores success, not a return: give the Transformer's --rtg"
    # (what the last line follows is gymnasium-robotics' note on its Adroit envs, printed on import)
    assert result.stderr.strip().splitlines()[-1] == expected and "Traceback" not in result.stderr
    assert not (tmp_path / "transformer").exists()  # nothing trained
