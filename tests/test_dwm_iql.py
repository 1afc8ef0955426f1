"""dwm_iql.py: the lambda-return, the expectile loss, the Tanh-Normal policy, the CLI in both modes."""

import math

import torch
from conftest import run_rl_script

import dwm_iql
import dwm_td3bc


def test_lambda_return_at_one_is_plain_diffusion_mve():
    torch.manual_seed(0)
    rewards, values = torch.randn(6, 5), torch.randn(6, 5)
    continues = torch.tensor(
        [[1.0] * 5, [1, 1, 0, 1, 1], [0, 1, 1, 1, 1], [1] * 5, [1, 1, 1, 1, 0], [1] * 5]
    )
    lam_one = dwm_iql.lambda_return(rewards, continues, values, gamma=0.9, lam=1.0)
    plain = dwm_td3bc.diffusion_mve_target(rewards, continues, values[:, -1], gamma=0.9)
    assert torch.allclose(lam_one, plain)


def test_lambda_return_at_one_half_on_hand_computed_numbers():
    rewards, values = (
        torch.tensor([[1.0, 2.0]]),
        torch.tensor([[10.0, 20.0]]),
    )  # V(s_{t+1}) = 10, V(s_{t+2}) = 20
    # Q_2 = 20; Q_1 = 2 + 0.9 (0.5 * 20 + 0.5 * 20) = 20; Q_0 = 1 + 0.9 (0.5 * 10 + 0.5 * 20) = 14.5
    target = dwm_iql.lambda_return(rewards, torch.ones(1, 2), values, gamma=0.9, lam=0.5)
    assert math.isclose(target.item(), 14.5, rel_tol=1e-6)
    # a terminal at step t: nothing after r_t counts
    assert (
        dwm_iql.lambda_return(
            rewards, torch.tensor([[0.0, 1.0]]), values, gamma=0.9, lam=0.5
        ).item()
        == 1.0
    )


def test_expectile_loss():
    difference = torch.tensor([2.0, -2.0])
    assert math.isclose(
        dwm_iql.expectile_loss(difference, 0.7).item(), (0.7 * 4 + 0.3 * 4) / 2, rel_tol=1e-6
    )
    assert math.isclose(dwm_iql.expectile_loss(torch.tensor([1.0]), 0.9).item(), 0.9, rel_tol=1e-6)


def test_tanh_normal_log_prob_is_the_change_of_variables_by_hand():
    """log pi(a|s) = log N(atanh a; mu(s), sigma) - log(1 - a^2), summed over action dimensions."""
    torch.manual_seed(0)
    actor = dwm_iql.Actor(4, 3)
    with torch.no_grad():
        actor.log_std.copy_(torch.tensor([-0.5, 0.0, 0.3]))
    obs, actions = torch.randn(7, 4), torch.rand(7, 3) * 1.8 - 0.9
    mean, std, u = actor.net(obs), actor.log_std.exp(), torch.atanh(actions)
    gaussian = -((u - mean) ** 2) / (2 * std**2) - torch.log(std) - 0.5 * math.log(2 * math.pi)
    by_hand = (gaussian - torch.log(1 - actions**2)).sum(-1)
    assert torch.allclose(actor.log_prob(obs, actions), by_hand, atol=1e-4)
    assert torch.allclose(
        actor(obs), torch.tanh(actor.net(obs))
    )  # evaluation takes the mean action


def test_tanh_normal_log_prob_is_bounded_at_the_action_bound():
    torch.manual_seed(0)
    actor = dwm_iql.Actor(4, 3)
    obs = torch.randn(5, 4)
    on_bound = torch.tensor([[1.0, -1.0, 0.0]]).expand(5, 3)
    log_prob = actor.log_prob(obs, on_bound)
    assert torch.isfinite(log_prob).all()
    assert torch.equal(log_prob, actor.log_prob(obs, on_bound * 0.999))


def test_dwm_iql_end_to_end(dwm_checkpoint, hopper_file, tmp_path):
    results = run_rl_script(
        "dwm_iql.py", hopper_file, tmp_path, "--checkpoint", dwm_checkpoint, "--horizon", "3",
        "--num-iterations", "60", "--eval-every", "60", "--batch-size", "64",
    )  # fmt: skip
    assert results["algorithm"] == "DWM-IQL" and results["dwm_checkpoint"] == str(dwm_checkpoint)
    assert results["config"]["lam"] == 0.95  # the lambda-return is DWM-IQL's default (paper App. E)


def test_model_free_iql_end_to_end(hopper_file, tmp_path):
    results = run_rl_script("dwm_iql.py", hopper_file, tmp_path, "--world-model", "none", "--num-iterations", "300",
                            "--eval-every", "300")  # fmt: skip
    assert results["algorithm"] == "IQL" and len(results["evaluations"]) == 1
