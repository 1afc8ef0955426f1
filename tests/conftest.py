"""Shared fixtures: tiny D4RL-format HDF5 files written from real gymnasium MuJoCo rollouts, tiny world models."""

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
from filelock import FileLock

ROOT = Path(__file__).resolve().parents[1]
# pytest-xdist runs a test per core (pyproject's -n auto): a torch of one thread in each, and in the
# scripts they start, since two threads a process beside the other worker oversubscribe the cores and
# the runs get several times slower (7 s to 51 s for a TD3+BC run here). Set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(items):
    """The smoke sweep first (the longest setup, one worker's), so the other worker overlaps it."""
    items.sort(key=lambda item: "test_sweep.py" not in item.nodeid)


def write_d4rl_file(
    path: Path, env_id: str, num_steps: int, max_episode_steps: int, seed: int
) -> dict:
    """Roll out Hopper-style envs and write the keys, dtypes and terminal/timeout semantics of D4RL v2.

    Episodes alternate between uniform random actions (hopper falls: a true terminal) and small actions
    (it stays up until the time limit: a timeout). D4RL marks a timeout on the last step of a truncated
    episode and a terminal where the env said `terminated`.
    """
    env = gym.make(env_id, max_episode_steps=max_episode_steps)
    rng = np.random.default_rng(seed)
    columns = {
        k: []
        for k in (
            "observations",
            "actions",
            "rewards",
            "next_observations",
            "terminals",
            "timeouts",
        )
    }
    qpos, qvel = [], []  # D4RL's infos: the simulator state before each step
    obs, _ = env.reset(seed=seed)
    episode = 0
    for _ in range(num_steps):
        scale = 1.0 if episode % 2 == 0 else 0.05
        action = (scale * rng.uniform(-1, 1, env.action_space.shape)).astype(np.float32)
        qpos.append(env.unwrapped.data.qpos.copy())
        qvel.append(env.unwrapped.data.qvel.copy())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(
            columns, (obs, action, reward, next_obs, terminated, truncated and not terminated)
        ):
            columns[key].append(value)
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    env.close()
    dtypes = {"terminals": bool, "timeouts": bool}
    with h5py.File(path, "w") as file:
        for key, values in columns.items():
            file.create_dataset(key, data=np.asarray(values, dtype=dtypes.get(key, np.float32)))
        file.create_dataset("infos/qpos", data=np.asarray(qpos))
        file.create_dataset("infos/qvel", data=np.asarray(qvel))
    return {key: np.asarray(values) for key, values in columns.items()}


@pytest.fixture(scope="session")
def made_once(tmp_path_factory, worker_id):
    """`made_once(name, make)`: the folder `name` that `make(folder)` fills, made once per test run in
    a folder every xdist worker shares (pytest-xdist's recipe: a lock, then the first worker makes it
    and the others read it). The tests only read what is in it; those that write beside a model
    share an xdist_group."""
    root = tmp_path_factory.getbasetemp()
    root = root.parent if worker_id != "master" else root

    def once(name: str, make) -> Path:
        folder = root / name
        with FileLock(f"{folder}.lock"):
            if not (folder / ".made").exists():
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir()
                make(folder)
                (folder / ".made").touch()
        return folder

    return once


@pytest.fixture(scope="session")
def hopper_file(made_once) -> Path:
    def write(folder: Path) -> None:
        write_d4rl_file(
            folder / "hopper-tiny-v2.hdf5", "Hopper-v4", 1500, max_episode_steps=60, seed=0
        )

    return made_once("data", write) / "hopper-tiny-v2.hdf5"


class PreloadedPython:
    """This worker's tests/preloaded_python.py: started at the first script run, kept for the rest."""

    process: subprocess.Popen | None = None

    @classmethod
    def run(cls, request: dict, timeout: float) -> int:
        if cls.process is None or cls.process.poll() is not None:
            cls.process = subprocess.Popen(
                [sys.executable, str(ROOT / "tests" / "preloaded_python.py")],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
            )  # fmt: skip
        expired = threading.Event()

        def kill(pid: int) -> None:
            expired.set()
            with contextlib.suppress(ProcessLookupError):  # it may end as the time does
                os.killpg(pid, signal.SIGKILL)

        try:
            cls.process.stdin.write(json.dumps(request) + "\n")
            cls.process.stdin.flush()
            pid = json.loads(cls.process.stdout.readline())["pid"]  # the script's, forked
            timer = threading.Timer(timeout, kill, (pid,))
            timer.start()
            returncode = json.loads(cls.process.stdout.readline())["returncode"]
            timer.cancel()
        except BaseException:  # an interrupted test: the next run starts a fresh one
            cls.process.kill()
            cls.process = None
            raise
        if expired.is_set():
            raise subprocess.TimeoutExpired(request["args"], timeout)
        return returncode


def run_script(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run one of the project's scripts as a user would (`python script args`), returning its output.

    It runs in a fork of tests/preloaded_python.py, which has imported torch and the other libraries
    once for this worker: the script's own `__main__`, argv, environment, exit code and output."""
    with tempfile.TemporaryDirectory() as folder:
        out, err = Path(folder, "stdout"), Path(folder, "stderr")
        request = {"script": str(ROOT / script), "args": list(map(str, args)), "cwd": str(ROOT),
                   "env": dict(os.environ), "stdout": str(out), "stderr": str(err)}  # fmt: skip
        returncode = PreloadedPython.run(request, timeout)
        command = [sys.executable, str(ROOT / script), *request["args"]]
        return subprocess.CompletedProcess(command, returncode, out.read_text(), err.read_text())


@pytest.fixture(scope="session")
def dwm_checkpoint(hopper_file, made_once) -> Path:
    """A tiny DWM trained for a few iterations by the real CLI (small preset)."""

    def train(output_dir: Path) -> None:
        result = run_script(
            "train_dwm.py", "--dataset-path", hopper_file, "--eval-env", "Hopper-v4", "--output-dir", output_dir,
            "--preset", "small", "--num-iterations", "30", "--log-every", "10", "--holdout-fraction", "0.2",
        )  # fmt: skip
        assert result.returncode == 0, result.stderr

    return made_once("dwm_runs", train) / "dwm" / "hopper-tiny-v2.pt"


def run_rl_script(script: str, hopper_file: Path, output_dir: Path, *args: str) -> dict:
    """Run an RL script end to end with a tiny budget; return its results.json after checking its form."""
    result = run_script(
        script, "--dataset-path", hopper_file, "--output-dir", output_dir, "--eval-episodes", "2", "--log-every", "50",
        *args,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (results_path,) = output_dir.glob("*/results.json")
    results = json.loads(results_path.read_text())
    assert (results_path.parent / "policy.pt").exists()
    assert {
        "config",
        "evaluations",
        "iterations_per_second",
        "wall_time_s",
        "cpu_time_s",
        "dwm_checkpoint",
    } <= results.keys()
    watch = {
        "mean_raw_target",
        "target_outside_fraction",
        "feasible_target_range",
        "data_return_max",
        "warned",
    }
    assert watch | {"warned_at", "diverged", "diverged_at", "target_bound"} <= set(results)
    for evaluation in results["evaluations"]:
        assert set(evaluation) == {
            "iteration", "return_mean", "return_std", "normalized_mean", "normalized_std", "mean_raw_target",
            "target_outside_fraction",
        }  # fmt: skip
        assert all(math.isfinite(value) for value in evaluation.values())
    assert results["iterations_per_second"] > 0 and results["wall_time_s"] > 0
    assert results["cpu_time_s"] > 0  # the process's CPU seconds
    assert results["iterations_done"] == results["config"]["num_iterations"]
    assert (
        "normalized score" in result.stdout
        and "it/s" in result.stdout
        and "| eta " in result.stdout
    )
    assert "nan" not in result.stdout  # no score is printed before the first evaluation
    return results


@pytest.fixture(scope="session")
def transformer_checkpoint(hopper_file, made_once) -> Path:
    """A tiny Transformer world model trained for a few iterations by the real CLI, on the DWM's held-out split."""

    def train(output_dir: Path) -> None:
        result = run_script(
            "transformer_mve.py", "--dataset-path", hopper_file, "--output-dir", output_dir, "--preset", "small",
            "--model-iterations", "20", "--model-batch-size", "16", "--warmup-steps", "5", "--log-every", "10",
            "--holdout-fraction", "0.2", "--model-only",
        )  # fmt: skip
        assert result.returncode == 0, result.stderr

    return made_once("transformer_runs", train) / "transformer" / "hopper-tiny-v2.pt"


@pytest.fixture(scope="session")
def onestep_checkpoint(hopper_file, made_once) -> Path:
    """A tiny one-step model trained by the real CLI on the DWM's held-out split, with a short OneStep-TD3BC run."""

    def train(output_dir: Path) -> None:
        results = run_rl_script(
            "onestep_mve.py", hopper_file, output_dir, "--algo", "td3bc", "--model-iterations", "200",
            "--holdout-fraction", "0.2", "--num-iterations", "100", "--eval-every", "100", "--batch-size", "64",
        )  # fmt: skip
        assert results["algorithm"] == "OneStep-TD3BC"

    return made_once("onestep", train) / "onestep" / "hopper-tiny-v2.pt"
