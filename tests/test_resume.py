"""--resume: a run cut at any point and resumed ends with the same evaluations, to the digit, as the
same run uninterrupted (one torch thread, CPU); what it keeps; its one-line errors (nothing to resume:
tests/test_bad_input.py)."""

import json
import subprocess
import sys
import time
from pathlib import Path

import torch
from conftest import ROOT, run_script

import dwm_td3bc


def uninterrupted_and_resumed(script: str, hopper_file: Path, folder: Path, *flags: str):
    """The run whole, and the run killed once its first resume.pt is written (somewhere before its
    second evaluation), then resumed: both results.json, and what the resumed run printed."""
    common = ["--dataset-path", hopper_file, "--eval-episodes", "2", "--log-every", "20", *flags]
    whole = run_script(script, *common, "--output-dir", folder / "whole")
    assert whole.returncode == 0, whole.stderr
    cut = folder / "cut"
    command = [sys.executable, str(ROOT / script), *map(str, common), "--output-dir", str(cut)]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    while not list(cut.glob("*/resume.pt")) and process.poll() is None:
        time.sleep(0.01)
    process.kill()
    process.wait()
    (state_path,) = cut.glob("*/resume.pt")
    state = torch.load(state_path, weights_only=True)
    assert state["iterations_done"] < state["flags"]["num_iterations"]  # cut before its end
    resumed = run_script(script, *common, "--output-dir", cut, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert (
        f"resuming {state_path.parent} from iteration {state['iterations_done']}" in resumed.stdout
    )
    assert f"iteration {state['iterations_done']}/" not in resumed.stdout  # it went on, not over
    (results,) = (
        json.loads(path.read_text()) for path in (folder / "whole").glob("*/results.json")
    )
    (again,) = (json.loads(path.read_text()) for path in cut.glob("*/results.json"))
    for clock in ("cpu_time_s", "wall_time_s"):  # they go on from the cut sitting's, not from 0
        assert again[clock] > state[clock] > 0, clock
    return results, again, resumed


def test_a_dwm_run_on_its_cached_futures_resumes_to_the_same_numbers(
    dwm_checkpoint, hopper_file, tmp_path
):
    flags = ("--checkpoint", dwm_checkpoint, "--futures-per-pair", "2", "--horizon", "3",
             "--num-iterations", "120", "--eval-every", "40", "--batch-size", "32")  # fmt: skip
    whole, resumed, output = uninterrupted_and_resumed(
        "dwm_td3bc.py", hopper_file, tmp_path, *flags
    )
    assert [e["iteration"] for e in whole["evaluations"]] == [40, 80, 120]
    assert resumed["evaluations"] == whole["evaluations"]  # every number, to the digit
    assert resumed["mean_raw_target"] == whole["mean_raw_target"]  # the target watch went on too
    assert "loaded 2 futures per pair" in output.stdout  # the cache is read, not sampled again
    assert resumed["rollout_cache"]["source"] == "loaded"

    # the same command again: the run is finished, and says so without training
    common = ["--dataset-path", hopper_file, "--output-dir", tmp_path / "cut", "--resume",
              "--eval-episodes", "2", "--log-every", "20", *flags]  # fmt: skip
    again = run_script("dwm_td3bc.py", *common)
    assert again.returncode == 0 and "has run its 120 iterations: finished" in again.stdout
    assert "evaluation at" not in again.stdout
    # other settings are refused, naming what differs and what it was
    other = run_script("dwm_td3bc.py", *common, "--horizon", "2", "--seed", "1")
    assert other.returncode == 1 and other.stderr.startswith("error: ")
    assert "was made with --horizon 3; give those or drop --resume" in other.stderr


def test_a_model_free_twin_resumes_to_the_same_numbers(hopper_file, tmp_path):
    flags = ("--world-model", "none", "--num-iterations", "90", "--eval-every", "30",
             "--batch-size", "32")  # fmt: skip
    whole, resumed, _ = uninterrupted_and_resumed("dwm_iql.py", hopper_file, tmp_path, *flags)
    assert [e["iteration"] for e in whole["evaluations"]] == [30, 60, 90]
    assert resumed["evaluations"] == whole["evaluations"]
    assert resumed["mean_raw_target"] == whole["mean_raw_target"]
    assert resumed["iterations_done"] == 90 and resumed["wall_time_s"] > 0


def test_the_training_state_puts_back_every_part_and_random_state(tmp_path):
    """save_training_state, then start_run --resume, in-process: the networks, a plain object's
    attributes and torch's generator are where they were when saved (the runs draw from no other
    generator: numpy's and Python's are seeded and left alone, so resume.pt holds torch's alone)."""
    args = dwm_td3bc.Args(output_dir=str(tmp_path))
    net = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(net.parameters())
    net(torch.ones(3)).sum().backward()
    optimizer.step()

    class Counter:  # a part without state_dict, kept by its attributes (as the target watch)
        def __init__(self):
            self.count, self.sums = 0, torch.zeros(2)

    counter = Counter()
    counter.count, counter.sums = 7, torch.tensor([1.0, 2.0])
    parts = {"net": net, "optimizer": optimizer, "counter": counter}
    torch.manual_seed(3)
    run_dir = tmp_path / "data__exp__1__100"
    results = {"iterations_done": 4, "evaluations": [{"x": 1.0}], "wall_time_s": 2.5}
    dwm_td3bc.save_training_state(run_dir, args, parts, results | {"train_time": 1.5})
    weights = net.weight.detach().clone()
    draws = torch.rand(2)

    with torch.no_grad():
        net.weight.zero_()
    counter.count, counter.sums = 0, torch.zeros(2)
    optimizer.state.clear()
    torch.manual_seed(0)
    args.resume = True
    found, state = dwm_td3bc.start_run(args, "data__exp__1", parts, torch.device("cpu"))
    assert found == run_dir and state["iterations_done"] == 4 and state["train_time"] == 1.5
    assert torch.equal(net.weight, weights) and optimizer.state  # Adam's moments are back
    assert counter.count == 7 and torch.equal(counter.sums, torch.tensor([1.0, 2.0]))
    assert torch.equal(torch.rand(2), draws)
