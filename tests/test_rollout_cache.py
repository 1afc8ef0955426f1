"""The rollout cache on disk: sampled once per DWM, data and settings, loaded by every later run.

One file serves DWM-TD3BC and DWM-IQL at any seed and horizon (both cache the DWM's whole futures);
another checkpoint, g_eval or M, or DWM-PQL's penalized targets, make a file of their own.
"""

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import run_script

import dwm_td3bc

# a few iterations and one evaluation episode: the runs are here for their cache, not their scores
TINY = ["--num-iterations", "20", "--eval-every", "20", "--eval-episodes", "1",
        "--batch-size", "32"]  # fmt: skip


def run(script, hopper_file, output_dir, checkpoint, name, *flags):
    """One run of `script` with the rollout cache (M = 2 unless `flags` say otherwise)."""
    result = run_script(
        script, "--dataset-path", hopper_file, "--output-dir", output_dir, "--exp-name", name,
        "--checkpoint", checkpoint, "--futures-per-pair", "2", *TINY, *flags,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (results_path,) = output_dir.glob(f"*__{name}__*/results.json")
    results = json.loads(results_path.read_text())
    source, m = results["rollout_cache"]["source"], results["config"]["futures_per_pair"]
    assert f"{source} {m} futures per pair in" in result.stdout  # the printout says it too
    return results


def cache_files(output_dir):
    return sorted((output_dir / "rollout_cache").glob("*.pt"))


@pytest.fixture(scope="module")
def first_run(dwm_checkpoint, hopper_file, tmp_path_factory):
    """An output dir where one DWM-TD3BC run (seed 1) has sampled the cache, and its results."""
    output_dir = tmp_path_factory.mktemp("first_run")
    return output_dir, run("dwm_td3bc.py", hopper_file, output_dir, dwm_checkpoint, "first")


@pytest.fixture
def output_dir(first_run, tmp_path):
    """A copy of the first run's output dir, for a test to add runs to."""
    shutil.copytree(first_run[0], tmp_path / "runs")
    return tmp_path / "runs"


def test_later_runs_of_any_seed_algorithm_or_horizon_load_the_one_cache(
    first_run, output_dir, dwm_checkpoint, hopper_file
):
    first = first_run[1]
    assert first["rollout_cache"]["source"] == "sampled"
    again = run("dwm_td3bc.py", hopper_file, output_dir, dwm_checkpoint, "again")
    flags = ["--seed", "2", "--horizon", "3"]
    iql = run("dwm_iql.py", hopper_file, output_dir, dwm_checkpoint, "iql", *flags)
    assert again["rollout_cache"]["source"] == iql["rollout_cache"]["source"] == "loaded"
    (path,) = cache_files(output_dir)
    assert again["rollout_cache"]["path"] == iql["rollout_cache"]["path"] == str(path)
    assert Path(first["rollout_cache"]["path"]).name == path.name
    # the cache's randomness is its own: seed 1 learns the same, the cache sampled or loaded
    assert again["evaluations"] == first["evaluations"]
    assert again["mean_raw_target"] == first["mean_raw_target"]


@pytest.mark.parametrize("case", ["another DWM", "another g_eval", "DWM-PQL"])
def test_another_dwm_g_eval_or_dwm_pql_samples_a_cache_of_its_own(
    case, output_dir, dwm_checkpoint, hopper_file
):
    """(Another M: the block's own hash, tested on its own below.)"""
    checkpoint, script, flags = dwm_checkpoint, "dwm_td3bc.py", []
    if case == "another DWM":
        state = torch.load(dwm_checkpoint, weights_only=True)
        weight = next(name for name in state["model"] if name.startswith("unet."))
        state["model"][weight] += 1e-3  # another DWM: its weights differ, not its file's name
        checkpoint = output_dir.parent / "other" / dwm_checkpoint.name
        checkpoint.parent.mkdir()
        torch.save(state, checkpoint)
    flags = ["--rtg", "0.6"] if case == "another g_eval" else flags
    script = "dwm_pql.py" if case == "DWM-PQL" else script  # the same settings, other content
    results = run(script, hopper_file, output_dir, checkpoint, "case", *flags)
    assert results["rollout_cache"]["source"] == "sampled"
    assert len(cache_files(output_dir)) == 2  # the first run's and this one's


def tiny_data(pairs: int) -> dwm_td3bc.Transitions:
    return dwm_td3bc.Transitions(torch.randn(pairs, 2), torch.randn(pairs, 1), torch.randn(pairs),
                                 torch.randn(pairs, 2), torch.ones(pairs))  # fmt: skip


def test_a_cached_future_read_back_from_disk_is_the_one_sampled(tmp_path):
    def rollout(batch):  # stands in for the DWM: random futures, with a terminal flag
        futures = torch.randn(len(batch.rewards), 4, 2)
        return dwm_td3bc.Futures(futures, futures[..., 0], futures[..., 1] > 0)

    data, checkpoint = tiny_data(6), tmp_path / "model.pt"
    checkpoint.write_bytes(b"stands in for a checkpoint: its bytes go into the cache's hash")
    args = dwm_td3bc.Args(futures_per_pair=3, cache_batch_size=4, output_dir=str(tmp_path))
    sampled, report = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {"rtg": 0.7}, args)
    loaded, again = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {"rtg": 0.7}, args)
    assert (report["source"], again["source"]) == ("sampled", "loaded")
    assert again["path"] == report["path"]
    assert [x.shape for x in loaded] == [(6, 3, 4, 2), (6, 3, 4), (6, 3, 4)]
    for saved, read in zip(sampled, loaded):
        assert saved.dtype == read.dtype and torch.equal(saved, read)
    assert torch.load(report["path"], weights_only=True)["key"] == {"rtg": 0.7, "M": 3}


def test_the_cache_draws_nothing_from_the_run_s_random_numbers(tmp_path):
    data, checkpoint = tiny_data(5), tmp_path / "model.pt"
    checkpoint.write_bytes(b"a checkpoint")

    def rollout(batch):
        return (torch.rand(len(batch.rewards)),)

    caches = []
    for seed, folder in ((0, "a"), (1, "b"), (0, "b")):  # sampled in a, sampled in b, loaded
        args = dwm_td3bc.Args(futures_per_pair=2, output_dir=str(tmp_path / folder))
        torch.manual_seed(seed)
        caches.append(dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)[0][0])
        after = torch.rand(3)
        torch.manual_seed(seed)
        assert torch.equal(after, torch.rand(3))  # the run's generator is where it was
    # the cache's own seed comes from its hash: the same futures whichever run samples them
    assert torch.equal(caches[0], caches[1]) and torch.equal(caches[1], caches[2])


def test_other_checkpoint_bytes_pairs_key_or_m_make_another_file(tmp_path):
    def rollout(batch):
        return (torch.rand(len(batch.rewards)),)

    checkpoint, other = tmp_path / "model.pt", tmp_path / "other" / "model.pt"
    checkpoint.write_bytes(b"a checkpoint")
    other.parent.mkdir()
    other.write_bytes(b"a checkpoinT")  # one byte apart, and the same name
    data, args = tiny_data(5), dwm_td3bc.Args(futures_per_pair=2, output_dir=str(tmp_path))
    settings = [(data, checkpoint, {"rtg": 0.7}), (data, other, {"rtg": 0.7}),
                (tiny_data(5), checkpoint, {"rtg": 0.7}),
                (data, checkpoint, {"rtg": 0.6})]  # fmt: skip
    reports = [dwm_td3bc.rollout_cache(rollout, *given, args)[1] for given in settings]
    args.futures_per_pair = 3
    reports.append(dwm_td3bc.rollout_cache(rollout, *settings[0], args)[1])
    args.cache_batch_size = 2  # the chunks of the DWM's calls change its samples
    reports.append(dwm_td3bc.rollout_cache(rollout, *settings[0], args)[1])
    assert [report["source"] for report in reports] == ["sampled"] * 6
    assert len({report["path"] for report in reports}) == 6
    assert reports[-1]["path"].endswith("-cpu-2.pt") and reports[-2]["path"].endswith(
        "-cpu-4096.pt"
    )


def test_a_cache_cut_short_on_disk_is_sampled_again_in_its_place(tmp_path, capsys):
    def rollout(batch):
        return (torch.rand(len(batch.rewards)),)

    data, checkpoint = tiny_data(5), tmp_path / "model.pt"
    checkpoint.write_bytes(b"a checkpoint")
    args = dwm_td3bc.Args(futures_per_pair=2, output_dir=str(tmp_path))
    (sampled,), report = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    path = Path(report["path"])
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])  # a disk that filled, a copy that stopped
    capsys.readouterr()
    (again,), report = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    printed = capsys.readouterr().out
    assert printed.startswith(f"warning: the rollout cache {path} cannot be read (")
    assert "sampling it again" in printed and "Traceback" not in printed
    assert report["source"] == "sampled again" and torch.equal(again, sampled)  # its own seed
    (loaded,), report = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    assert report["source"] == "loaded" and torch.equal(loaded, sampled)  # the whole file again


def test_a_build_cut_short_goes_on_from_its_last_saved_chunk_to_the_same_futures(tmp_path):
    """Every 100th chunk the build is on disk; a run cut after it samples only the chunks after it,
    with the seeds the uninterrupted build would have used, and its clock counts the earlier part."""
    calls, cut_at = [], [151]  # the probe, 149 chunks, then a cut in the middle of the second 100

    def rollout(batch):
        calls.append(len(batch.rewards))
        if cut_at and len(calls) == cut_at[0]:
            cut_at.clear()
            raise KeyboardInterrupt
        return (torch.rand(len(batch.rewards)), torch.randn(len(batch.rewards), 3))

    data, checkpoint = tiny_data(250), tmp_path / "model.pt"
    checkpoint.write_bytes(b"a checkpoint")
    args = dwm_td3bc.Args(futures_per_pair=2, cache_batch_size=2, output_dir=str(tmp_path / "cut"))
    with pytest.raises(KeyboardInterrupt):  # one pair (two futures) a chunk: 250 chunks
        dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    (path,) = (tmp_path / "cut" / "rollout_cache").glob("*.pt")
    saved = torch.load(path, weights_only=True)
    assert len(saved["chunks"]) == 100 and saved["seconds"] > 0  # the last save before the cut
    calls.clear()
    resumed, report = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    assert calls == [1] + [2] * 150  # the probe, then only the 150 chunks after the saved ones
    assert report["source"] == "sampled" and report["seconds"] >= saved["seconds"]
    args.output_dir = str(tmp_path / "whole")
    whole, _ = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    assert len(calls) == 1 + 150 + 1 + 250 and len(whole) == 2
    for cut, uncut in zip(resumed, whole):
        assert cut.shape == uncut.shape and torch.equal(cut, uncut)
    assert not torch.equal(whole[1][0], whole[1][1])  # a pair's two futures differ,
    assert not torch.equal(whole[0][0], whole[0][1])  # and two chunks' (their seeds differ)
