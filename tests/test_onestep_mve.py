"""onestep_mve.py: the Gaussian likelihood, the termination rule, MVE rollouts and the CLI."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import run_rl_script, run_script

import onestep_mve


def test_gaussian_nll_matches_torch_distributions():
    torch.manual_seed(0)
    mean, variance, target = torch.randn(5, 4), torch.rand(5, 4) + 0.1, torch.randn(5, 4)
    expected = -torch.distributions.Normal(mean, variance.sqrt()).log_prob(target).sum(-1).mean()
    assert torch.allclose(onestep_mve.gaussian_nll(mean, variance, target), expected)


@pytest.mark.parametrize(("env_id", "task"), [("Hopper-v4", "hopper"), ("Walker2d-v4", "walker2d")])
def test_termination_rule_matches_the_simulator(env_id, task):
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    terminals, predicted = [], []
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        terminals.append(terminated)
        predicted.append(bool(onestep_mve.terminated(task, torch.as_tensor(obs))))
        if terminated or truncated:
            obs, _ = env.reset()
    assert sum(terminals) >= 3 and predicted == terminals
    assert not onestep_mve.terminated("halfcheetah", torch.zeros(3, 17)).any()


def falling_hopper_model() -> onestep_mve.GaussianDynamics:
    """A real GaussianDynamics whose weights make z fall by 0.3 a step with reward 1, nearly without noise."""
    model = onestep_mve.GaussianDynamics(
        {"dataset": "toy", "obs_dim": 11, "act_dim": 3, "heldout_episodes": []}
    )
    with torch.no_grad():
        for net in (model.mean_net, model.variance_net):
            net[-1].weight.zero_()
            net[-1].bias.zero_()
        model.variance_net[-1].bias.fill_(-30.0)  # softplus(-30) ~ 1e-13
        model.input_mean.zero_()
        model.input_std.fill_(1.0)
        model.target_std.fill_(1.0)
        model.target_mean.zero_()
        model.target_mean[0], model.target_mean[-1] = -0.3, 1.0  # delta z, reward
    return model


def test_rollout_has_the_right_length_and_stops_at_a_terminal():
    model = falling_hopper_model()
    states, actions = torch.zeros(2, 11), torch.zeros(2, 3)
    states[:, 0] = 1.2  # z: 0.9 after one step (healthy), 0.6 after two (fallen)
    calls = []

    def policy(s):
        calls.append(len(s))
        return torch.zeros(len(s), 3)

    rewards, continues, future, uncertainty = onestep_mve.imagined_rollout(
        model, policy, states, actions, 4, "hopper"
    )
    assert rewards.shape == continues.shape == uncertainty.shape == (2, 4) and future.shape == (
        2,
        4,
        11,
    )
    assert calls == [2, 2, 2]  # the policy picks the actions of steps t+1, t+2, t+3
    assert torch.allclose(future[0, :, 0], torch.tensor([0.9, 0.6, 0.3, 0.0]), atol=1e-2)
    assert continues[0].tolist() == [1.0, 0.0, 0.0, 0.0]
    # y = r_t + gamma r_{t+1}, and nothing after the terminal at s_{t+2}: 1 + 0.5 = 1.5
    target = onestep_mve.mve_target(rewards, continues, torch.full((2,), 100.0), gamma=0.5)
    assert torch.allclose(target, torch.full((2,), 1.5), atol=1e-2)


@pytest.mark.parametrize(("algo", "name"), [("iql", "OneStep-IQL"), ("pql", "OneStep-PQL")])
def test_cli_end_to_end_for_each_algo(onestep_checkpoint, hopper_file, tmp_path, algo, name):
    results = run_rl_script(
        "onestep_mve.py", hopper_file, tmp_path, "--algo", algo, "--model-checkpoint", onestep_checkpoint,
        "--horizon", "2", "--num-iterations", "100", "--eval-every", "100", "--batch-size", "64",
    )  # fmt: skip
    assert results["algorithm"] == name and results["model_checkpoint"] == str(onestep_checkpoint)


def test_checkpoint_of_another_dataset_is_refused(onestep_checkpoint, hopper_file, tmp_path):
    other = tmp_path / "other-tiny-v2.hdf5"
    other.write_bytes(hopper_file.read_bytes())
    result = run_script(
        "onestep_mve.py", "--dataset-path", other, "--model-checkpoint", onestep_checkpoint
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert (
        "was trained on 'hopper-tiny-v2', not 'other-tiny-v2'"
        in result.stderr.strip().splitlines()[-1]
    )
