"""dwm_pql.py: the uncertainty-penalized rewards, the CLI in both modes."""

import torch
from conftest import run_rl_script

import dwm_pql


def test_penalized_rewards_on_a_hand_made_batch():
    # one pair, m = 2 samples, T = 3 steps, 1-dimensional states
    rewards = torch.tensor([[[1.0, 2.0, 9.0], [3.0, 2.0, -9.0]]])
    states = torch.tensor([[[[0.0], [1.0], [0.0]], [[0.0], [1.0], [2.0]]]])
    penalized = dwm_pql.penalized_rewards(rewards, states, kappa=0.1)
    # step t: mean 2, max gap (1 - 3)^2 + (1 - 1)^2 = 4 -> 2 - 0.4; step t+1: mean 2, gap 0 + (0 - 2)^2 = 4 -> 1.6
    # the last step has no next state and is dropped
    assert penalized.shape == (1, 2)
    assert torch.allclose(penalized, torch.tensor([[1.6, 1.6]]))
    # identical samples: no penalty, the mean reward
    same = dwm_pql.penalized_rewards(rewards[:, :1].repeat(1, 3, 1), states[:, :1].repeat(1, 3, 1, 1), kappa=1.0)
    assert torch.allclose(same, torch.tensor([[1.0, 2.0]]))


def test_dwm_pql_end_to_end(dwm_checkpoint, hopper_file, tmp_path):
    results = run_rl_script(
        "dwm_pql.py", hopper_file, tmp_path, "--checkpoint", dwm_checkpoint, "--horizon", "3",
        "--num-iterations", "100", "--eval-every", "100", "--batch-size", "32", "--num-samples", "3",
    )  # fmt: skip
    assert results["algorithm"] == "DWM-PQL" and results["config"]["num_samples"] == 3


def test_model_free_pql_end_to_end(hopper_file, tmp_path):
    results = run_rl_script("dwm_pql.py", hopper_file, tmp_path, "--world-model", "none", "--num-iterations", "300",
                            "--eval-every", "300")  # fmt: skip
    assert results["algorithm"] == "PQL (no model)"
