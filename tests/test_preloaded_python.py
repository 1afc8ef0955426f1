"""The tests' script runner (a fork of tests/preloaded_python.py) against `python script.py` itself."""

import subprocess
import sys

import pytest
from conftest import ROOT, run_script


@pytest.mark.parametrize(
    "args",
    [
        ("--help",),
        ("--env", "nope-v2"),
        ("--dataset-path", "missing.hdf5", "--eval-env", "Hopper-v4"),
    ],
    ids=["help", "unknown-env", "missing-file"],
)
def test_a_script_run_in_the_fork_says_and_exits_as_in_a_fresh_interpreter(args):
    fresh = subprocess.run(
        [sys.executable, str(ROOT / "dwm_iql.py"), *args],
        capture_output=True, text=True, cwd=ROOT, check=False,
    )  # fmt: skip
    forked = run_script("dwm_iql.py", *args)
    assert (forked.returncode, forked.stdout, forked.stderr) == (
        fresh.returncode, fresh.stdout, fresh.stderr,
    )  # fmt: skip
    assert fresh.returncode == (0 if args == ("--help",) else 1)


def test_a_script_past_its_time_is_killed_and_reported_as_subprocess_does(hopper_file, tmp_path):
    args = ("--dataset-path", hopper_file, "--eval-env", "Hopper-v4", "--output-dir", tmp_path)
    with pytest.raises(subprocess.TimeoutExpired):
        run_script("dwm_td3bc.py", *args, "--world-model", "none", timeout=3)
    assert run_script("dwm_iql.py", "--help").returncode == 0  # the next run finds it ready
