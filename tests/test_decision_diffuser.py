"""decision_diffuser.py: the inverse dynamics model, the plan's inpainting, the replanning loop and the CLI."""

import json

import gymnasium as gym
import h5py
import numpy as np
import torch
from conftest import run_script

import decision_diffuser

CONFIG = {
    "obs_dim": 11, "act_dim": 3, "sequence_length": 8, "diffusion_steps": 5, "dim": 8, "dim_mults": [1, 2],
    "prediction": "x0", "state_normalizer": "gaussian", "num_quantiles": 11,
}  # fmt: skip


def transitions(hopper_file, count: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    with h5py.File(hopper_file) as file:
        keys = ("observations", "next_observations", "actions")
        return tuple(torch.as_tensor(file[key][:count], dtype=torch.float32) for key in keys)


def test_inverse_dynamics_fits_a_tiny_batch_and_drops_out_only_in_training(hopper_file):
    torch.manual_seed(0)
    model = decision_diffuser.DecisionDiffuser(CONFIG)
    states, next_states, actions = transitions(hopper_file)
    windows = torch.stack(
        [states, next_states], dim=1
    )  # (batch, 2, obs_dim): the loss reads the first pair
    window_actions = torch.stack([actions, torch.zeros_like(actions)], dim=1)
    optimizer = torch.optim.Adam(model.inverse_dynamics.parameters(), lr=2e-3)
    first = decision_diffuser.inverse_dynamics_loss(model, windows, window_actions).item()
    for _ in range(120):
        loss = decision_diffuser.inverse_dynamics_loss(model, windows, window_actions)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < 0.1 * first
    pairs = torch.cat([states, next_states], dim=-1)
    model.train()
    assert not torch.equal(
        model.inverse_dynamics(pairs), model.inverse_dynamics(pairs)
    )  # dropout 0.1
    model.eval()
    assert torch.equal(model.inverse_dynamics(pairs), model.inverse_dynamics(pairs))
    layers = [layer for layer in model.inverse_dynamics if isinstance(layer, torch.nn.Linear)]
    assert [layer.out_features for layer in layers] == [
        1024,
        1024,
        3,
    ]  # paper App. D: 3 layers, 1024 units


def test_a_plan_starts_at_s_t_and_every_step_replans(hopper_file):
    torch.manual_seed(0)
    model = decision_diffuser.DecisionDiffuser(CONFIG).eval()
    states, _, _ = transitions(hopper_file, 5)
    normalized = model.normalize_states(states)
    plan = decision_diffuser.denoise(
        model, model.known_values(normalized), model.null_action(5), torch.ones(5), 1.2, 3, 0.5
    )
    assert plan.shape == (5, 8, 11)
    assert torch.equal(plan[:, 0], normalized)  # s_t inpainted
    assert not torch.allclose(plan[:, 1], plan[:, 2])

    planner = decision_diffuser.Planner(model, 0.7, decision_diffuser.Args())
    actions = planner(states)
    assert actions.shape == (5, 3) and actions.abs().max() <= 1 and len(planner.seconds) == 1
    torch.manual_seed(1)
    returns, per_episode, per_action = decision_diffuser.evaluate_planner(
        planner, decision_diffuser.TASKS["hopper"], 2, 0
    )
    # replay the same episodes step by step with the same noise: one plan per environment step, timed per episode
    torch.manual_seed(1)
    env, lengths, totals = gym.make("Hopper-v4"), [], []
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        done, steps, total = False, 0, 0.0
        while not done:
            with torch.no_grad():
                action = planner(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            done, steps, total = terminated or truncated, steps + 1, total + reward
        lengths.append(steps)
        totals.append(total)
    assert (
        np.allclose(returns, totals) and len(per_action) == sum(lengths) and len(per_episode) == 2
    )
    assert np.isclose(per_episode[0], sum(per_action[: lengths[0]]))
    assert np.isclose(per_episode[1], sum(per_action[lengths[0] :]))


def test_the_cli_trains_evaluates_and_writes_results(hopper_file, tmp_path):
    result = run_script(
        "decision_diffuser.py", "--dataset-path", hopper_file, "--output-dir", tmp_path, "--preset", "small",
        "--sequence-length", "8", "--num-iterations", "20", "--eval-every", "10", "--eval-episodes", "2",
        "--log-every", "10",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert (
        "it/s" in result.stdout
        and "inverse dynamics" in result.stdout
        and "ms per action" in result.stdout
    )
    (results_path,) = tmp_path.glob("*/results.json")
    results = json.loads(results_path.read_text())
    assert results["algorithm"] == "DD" and results["iterations_done"] == 20
    assert [e["iteration"] for e in results["evaluations"]] == [10, 20]
    assert results["config"]["rtg"] == 0.7  # the DWM scripts' default g_eval for hopper
    timing = {
        f"inference_s_per_{unit}_{stat}"
        for unit in ("episode", "action")
        for stat in ("mean", "std")
    }
    assert all(timing <= set(evaluation) for evaluation in results["evaluations"])
    assert (
        results["inference_s_per_episode_mean"]
        == results["evaluations"][-1]["inference_s_per_episode_mean"]
    )
    model, policy = decision_diffuser.load_policy(
        results_path.parent / "policy.pt", torch.device("cpu")
    )
    assert policy["iteration"] == 20 and model.horizon == 8
    assert model.act(torch.zeros(1, 11), 0.7, 1.2, 3, 0.5).shape == (1, 3)
