"""benchmarks/gpu_check.py, the check a GPU user runs: here on the CPU at a tiny budget (so that its
code is never stale), and on CUDA where a GPU is."""

import pytest
import torch
from conftest import run_script

RUNS = [
    "train_dwm.py --preset small (resumed at half)", "train_dwm.py --preset paper",
    "dwm_td3bc.py (cache sampled)", "dwm_iql.py (cache loaded)", "dwm_pql.py",
    "dwm_iql_relabel.py", "onestep_mve.py", "transformer_mve.py", "data_augmentation.py",
    "decision_diffuser.py", "dwm_td3bc.py --world-model none (killed, resumed)",
    "policy.pt on the CPU",
]  # fmt: skip


def check(device: str, hopper_file, tmp_path) -> list[list[str]]:
    result = run_script(
        "benchmarks/gpu_check.py", "--device", device, "--iterations", "8", "--batch-size", "8",
        "--paper-iterations", "1",
        "--dataset-path", hopper_file, "--output-dir", tmp_path, timeout=900,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("gpu_check on ") and "8 iterations a run" in lines[0]
    table = [line.strip("| ").split(" | ") for line in lines if line.startswith("| ")]
    assert table[0] == ["run", "it/s", "peak GPU memory", "note"]
    assert [cells[0] for cells in table[2:]] == RUNS
    for cells in table[2:-1]:
        assert float(cells[1]) > 0  # iterations per second of every run
    assert table[4][3].endswith(" futures/s") and float(table[4][3].split()[0]) > 0
    assert table[-1][3].startswith("return ")  # the README's recipe loaded and evaluated it
    return table[2:-1]


def test_the_gpu_check_runs_every_cli_on_the_cpu(hopper_file, tmp_path):
    assert {cells[2] for cells in check("cpu", hopper_file, tmp_path)} == {"none"}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_gpu_check_runs_every_cli_on_cuda(hopper_file, tmp_path):
    for cells in check("cuda", hopper_file, tmp_path):
        assert cells[2].endswith(" MiB") and int(cells[2].split()[0]) > 0
