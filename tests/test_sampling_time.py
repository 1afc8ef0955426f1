"""benchmarks/sampling_time.py: autoregressive diffusion's rollout (length, terminals) and the benchmark's CLI."""

import json

import torch
from conftest import run_script

import train_dwm
from benchmarks import sampling_time

CONFIG = {
    "obs_dim": 11, "act_dim": 3, "sequence_length": 4, "diffusion_steps": 5, "dim": 8, "dim_mults": [1, 2],
    "prediction": "x0", "state_normalizer": "gaussian", "num_quantiles": 11,
}  # fmt: skip


def one_step_model(terminal: bool, reward: float) -> train_dwm.DiffusionWorldModel:
    """A real DWM of T = 4 whose x0 clip fixes the terminal flag and the reward (the last sampling step returns the
    clipped x0 estimate itself), so that a rollout's terminals are known in advance."""
    model = train_dwm.DiffusionWorldModel(CONFIG).eval()
    model.reward_range.copy_(torch.tensor([0.0, 2.0]))
    flag = 1.0 if terminal else -1.0
    model.x0_low[-2:] = torch.tensor(
        [reward - 1.0, flag]
    )  # reward in [-1, 1] is (r - 0) / 2 * 2 - 1 = r - 1
    model.x0_high[-2:] = torch.tensor([reward - 1.0, flag])
    return model


def test_an_ad_rollout_calls_the_policy_at_every_imagined_step():
    torch.manual_seed(0)
    calls = []

    def policy(states):
        calls.append(states.clone())
        return torch.zeros(len(states), 3)

    states, actions = torch.randn(6, 11), torch.zeros(6, 3)
    rewards, continues, last = sampling_time.autoregressive_rollout(
        one_step_model(terminal=False, reward=0.5),
        policy,
        states,
        actions,
        torch.ones(6),
        5,
        1.2,
        3,
    )
    assert rewards.shape == continues.shape == (6, 5) and last.shape == (6, 11)
    assert len(calls) == 4 and all(c.shape == (6, 11) for c in calls)  # a_{t+1}, ..., a_{t+4}
    assert torch.allclose(rewards, torch.full((6, 5), 0.5), atol=1e-5)
    assert torch.equal(continues, torch.ones(6, 5))
    assert not torch.allclose(calls[0], states) and not torch.allclose(
        last, calls[-1]
    )  # each step moves on


def test_an_ad_rollout_stops_at_a_sampled_terminal():
    torch.manual_seed(0)
    states = torch.randn(4, 11)
    rewards, continues, last = sampling_time.autoregressive_rollout(
        one_step_model(terminal=True, reward=1.0), lambda s: torch.zeros(len(s), 3), states, torch.zeros(4, 3),
        torch.ones(4), 3, 1.2, 3,
    )  # fmt: skip
    assert torch.equal(
        continues, torch.zeros(4, 3)
    )  # the first transition ends the episode, and it stays ended
    assert torch.equal(
        last, states
    )  # absorbing: the terminal state, never an imagined state past it
    target = sampling_time.dwm_td3bc.diffusion_mve_target(
        rewards, continues, torch.full((4,), 100.0), 0.99
    )
    assert torch.allclose(
        target, torch.ones(4), atol=1e-5
    )  # r_t alone: no reward and no bootstrap after it


def test_the_benchmark_runs_end_to_end(hopper_file, tmp_path):
    output = tmp_path / "sampling_time.json"
    result = run_script(
        "benchmarks/sampling_time.py", "--dataset-path", hopper_file, "--eval-env", "Hopper-v4", "--batch-size", "4",
        "--repeats", "2", "--episodes", "1", "--horizons", "1", "5", "--output", output,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(output.read_text())
    sampling = report["sampling"]
    # timings are measurements, not test outcomes (a loaded machine reorders them): the report's form only; the
    # sampler calls per step are checked above on a scripted model
    assert set(sampling) == {"1", "5"} and all(
        set(row) == {"dwm_s", "ad_s"} for row in sampling.values()
    )
    assert {"dd", "td3bc"} <= set(report["acting"]) and "action_s" in report["acting"]["dd"]
    assert (
        "| AD / DWM, ours |" in result.stdout
        and "| inference ms per action, ours |" in result.stdout
    )
