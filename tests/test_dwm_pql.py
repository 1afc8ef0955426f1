"""dwm_pql.py: the uncertainty-penalized rewards, the CLI in both modes."""

import pytest
import torch
from conftest import run_rl_script

import dwm_pql


def test_penalized_rewards_on_a_hand_made_batch():
    # one pair, m = 2 samples, T = 3 steps, 1-dimensional states, no terminal
    rewards = torch.tensor([[[1.0, 2.0, 9.0], [3.0, 2.0, -9.0]]])
    states = torch.tensor([[[[0.0], [1.0], [0.0]], [[0.0], [1.0], [2.0]]]])
    terminals = torch.zeros(1, 2, 3, dtype=torch.bool)
    penalized = dwm_pql.penalized_rewards(rewards, states, terminals, kappa=0.1)
    # step t: mean 2, max gap (1 - 3)^2 + (1 - 1)^2 = 4 -> 2 - 0.4; step t+1: mean 2, gap 0 + (0 - 2)^2 = 4 -> 1.6
    # the last step has no next state and is dropped
    assert penalized.shape == (1, 2)
    assert torch.allclose(penalized, torch.tensor([[1.6, 1.6]]))
    # identical samples: no penalty, the mean reward
    same = dwm_pql.penalized_rewards(
        rewards[:, :1].repeat(1, 3, 1),
        states[:, :1].repeat(1, 3, 1, 1),
        terminals[:, :1].repeat(1, 3, 1),
        kappa=1.0,
    )
    assert torch.allclose(same, torch.tensor([[1.0, 2.0]]))


def test_a_sample_that_has_ended_leaves_the_mean_and_the_spread():
    # sample 2 terminates at step t: after it the DWM gives absorbing zeros and its frozen terminal state
    rewards = torch.tensor([[[1.0, 2.0, 9.0], [3.0, 0.0, 0.0]]])
    states = torch.tensor([[[[0.0], [1.0], [0.0]], [[0.0], [1.0], [1.0]]]])
    terminals = torch.tensor([[[False, False, False], [True, True, True]]])
    penalized = dwm_pql.penalized_rewards(rewards, states, terminals, kappa=0.1)
    # step t: both run, mean 2, gap (1 - 3)^2 + (1 - 1)^2 = 4 -> 1.6; step t+1: sample 1 alone, 2 with no penalty
    # (with sample 2's zeros: mean 1, gap (2 - 0)^2 + (0 - 1)^2 = 5 -> 0.5)
    assert torch.allclose(penalized, torch.tensor([[1.6, 2.0]]))
    # the target follows sample 1, which runs on: y = 1.6 + 0.5 * 2.0 + 0.25 * V
    continues = 1.0 - terminals[:, 0, :2].float()
    assert dwm_pql.diffusion_mve_target(
        penalized, continues, torch.tensor([4.0]), 0.5
    ).item() == pytest.approx(3.6)


def test_dwm_pql_end_to_end(dwm_checkpoint, hopper_file, tmp_path):
    results = run_rl_script(
        "dwm_pql.py", hopper_file, tmp_path, "--checkpoint", dwm_checkpoint, "--horizon", "3",
        "--num-iterations", "60", "--eval-every", "60", "--batch-size", "32", "--num-samples", "3",
    )  # fmt: skip
    assert results["algorithm"] == "DWM-PQL" and results["config"]["num_samples"] == 3


def test_model_free_pql_end_to_end(hopper_file, tmp_path):
    results = run_rl_script("dwm_pql.py", hopper_file, tmp_path, "--world-model", "none", "--num-iterations", "300",
                            "--eval-every", "300")  # fmt: skip
    assert results["algorithm"] == "PQL (no model)"
