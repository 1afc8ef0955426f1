"""train_dwm.py: the D4RL data block, windows and RTG, normalizers, diffusion math, sampling, the CLI."""

import json
import math

import h5py
import numpy as np
import pytest
import torch
from conftest import run_script, write_d4rl_file

import train_dwm as dwm


def tiny_config(
    obs_dim=3, act_dim=2, horizon=4, diffusion_steps=5, prediction="epsilon", state_normalizer="cdf"
):
    return {
        "dataset": "toy", "task": "hopper", "eval_env": "Hopper-v4", "obs_dim": obs_dim, "act_dim": act_dim,
        "sequence_length": horizon, "diffusion_steps": diffusion_steps, "dim": 8, "dim_mults": [1, 2],
        "prediction": prediction, "state_normalizer": state_normalizer, "num_quantiles": 11, "gamma": 0.99,
        "rtg_scale": 400.0, "heldout_episodes": [],
    }  # fmt: skip


def toy_dataset(rewards_per_episode, terminal_per_episode, obs_dim=3, act_dim=2) -> dwm.Dataset:
    rewards = np.concatenate(rewards_per_episode).astype(np.float32)
    n = len(rewards)
    terminals = np.zeros(n, bool)
    ends = np.cumsum([len(r) for r in rewards_per_episode])
    terminals[ends[np.asarray(terminal_per_episode)] - 1] = True
    observations = np.arange(n * obs_dim, dtype=np.float32).reshape(n, obs_dim)
    return dwm.Dataset(
        "toy", "hopper", "Hopper-v4", observations, np.full((n, act_dim), 0.5, np.float32), rewards,
        observations + 1000, terminals, ends, "--env toy", dwm.TASKS["hopper"],
    )  # fmt: skip


# --- the loader on a real D4RL-format file ---


def test_loader_reads_real_rollouts(hopper_file):
    data = dwm.load_dataset("hopper-medium-v2", str(hopper_file), "unused", "Hopper-v4")
    with h5py.File(hopper_file) as file:
        terminals, timeouts = file["terminals"][()], file["timeouts"][()]
    assert terminals.sum() >= 1 and timeouts.sum() >= 1
    assert data.name == "hopper-tiny-v2" and data.task == "hopper" and data.eval_env == "Hopper-v4"
    assert data.observations.shape == (1500, 11) and data.actions.shape == (1500, 3)
    assert data.observations.dtype == np.float32 and data.rewards.shape == (1500,)
    # every terminal or timeout closes an episode, including the timeout steps D4RL's qlearning_dataset drops
    expected_ends = np.flatnonzero(terminals | timeouts) + 1
    assert np.array_equal(data.episode_ends[: len(expected_ends)], expected_ends)
    assert data.episode_ends[-1] == 1500
    assert np.array_equal(data.terminals, terminals)


def test_an_unflagged_seam_splits_episodes(tmp_path, hopper_file):
    # two files joined without a flag between them, as in a concatenated medium-expert file
    path = tmp_path / "joined.hdf5"
    with h5py.File(hopper_file) as source, h5py.File(path, "w") as target:
        first_end = int(np.flatnonzero(source["timeouts"][()])[0]) + 1  # a timeout episode ...
        for key in dwm.D4RL_KEYS:
            values = source[key][()]
            if key == "timeouts":
                values[first_end - 1] = False  # ... whose flag is lost at the seam
            target.create_dataset(key, data=values)
    data = dwm.load_dataset("hopper-medium-v2", str(path), "unused", "Hopper-v4")
    reference = dwm.load_dataset("hopper-medium-v2", str(hopper_file), "unused", "Hopper-v4")
    assert first_end in data.episode_ends
    assert np.array_equal(data.episode_ends, reference.episode_ends)


def test_rollout_file_has_d4rl_semantics(tmp_path):
    columns = write_d4rl_file(
        tmp_path / "f.hdf5", "Hopper-v4", num_steps=200, max_episode_steps=60, seed=3
    )
    ends = np.flatnonzero(columns["terminals"] | columns["timeouts"])
    # next_observations of a step is the observation of the next step inside an episode
    inside = np.setdiff1d(np.arange(199), ends)
    assert np.allclose(columns["next_observations"][inside], columns["observations"][inside + 1])
    assert not np.any(columns["terminals"] & columns["timeouts"])


# --- windows and the return-to-go ---


def test_windows_and_rtg_against_hand_computed_values():
    # episode 0 ends in a terminal after 3 steps; episode 1 is cut by a timeout after 4 steps
    data = toy_dataset([[1.0, 2.0, 3.0], [4.0, 4.0, 4.0, 4.0]], [True, False])
    windows = dwm.build_windows(data, horizon=2, gamma=0.5)
    # terminal episode: 3 windows (padded with one absorbing step); timeout episode: 4 - 2 + 1 = 3 windows
    assert windows.starts.tolist() == [0, 1, 2, 4, 5, 6]
    assert windows.episodes.tolist() == [0, 0, 0, 1, 1, 1]
    assert windows.inside.tolist() == [True, True, False, True, True, True]
    # g_2 = 3, g_1 = 2 + 0.5 * 3 = 3.5, g_0 = 1 + 0.5 * 3.5 = 2.75; timeout episode: 4 + 2 + 1 + 0.5 = 7.5, ...
    expected_rtg = np.array([2.75, 3.5, 3.0, 0.0, 7.5, 7.0, 6.0, 4.0]) / 400.0
    assert np.allclose(windows.rtg, expected_rtg)
    # the padding step is absorbing: the terminal state, zero reward, terminated
    assert np.array_equal(windows.states[3], data.next_observations[2])
    assert windows.rewards[3] == 0.0
    assert windows.terminated.tolist() == [False, False, True, True, False, False, False, False]


def test_normalizers_are_fit_on_real_steps_not_the_padding():
    # episode 0 ends in a terminal (padded with zero rewards), every real reward is at least 1
    data = toy_dataset([[1.0, 2.0, 3.0], [4.0, 4.0, 4.0, 4.0]], [True, False])
    windows = dwm.build_windows(data, horizon=4, gamma=0.99)
    assert windows.real.tolist() == [True] * 3 + [False] * 3 + [True] * 4
    model = dwm.DiffusionWorldModel(tiny_config())
    dwm.fit_normalizers(model, windows)
    assert model.reward_range.tolist() == [1.0, 4.0]
    # the x0 clip is the training table's range in the model's space: the padding's zero reward lies below -1
    assert math.isclose(
        model.x0_low[-2].item(),
        dwm.normalize_rewards(model, torch.tensor(0.0)).item(),
        rel_tol=1e-6,
    )
    assert model.x0_high[-2] == 1 and model.x0_low[:3].tolist() == [-1, -1, -1]


def test_heldout_episodes_do_not_depend_on_seed():
    first = dwm.heldout_episodes(100, 0.05)
    assert len(first) == 5 and np.array_equal(first, dwm.heldout_episodes(100, 0.05))
    assert len(dwm.heldout_episodes(1, 0.5)) == 0


# --- normalizers ---


def test_normalizers_round_trip():
    rng = np.random.default_rng(0)
    data = toy_dataset([rng.normal(size=50)], [False])
    data = data._replace(observations=(rng.normal(size=(50, 3)) * [1, 10, 0.1]).astype(np.float32))
    model = dwm.DiffusionWorldModel(tiny_config() | {"num_quantiles": 1001})
    windows = dwm.build_windows(data, horizon=4, gamma=0.99)
    dwm.fit_normalizers(model, windows)
    states = torch.as_tensor(data.observations)
    normalized = model.normalize_states(states)
    assert normalized.min() >= -1 and normalized.max() <= 1
    assert normalized.min() == -1 and normalized.max() == 1  # the data's extremes map to the ends
    assert torch.allclose(model.unnormalize_states(normalized), states, atol=1e-4)
    # a CDF normalizer spreads each dimension uniformly: the median maps to about 0
    assert torch.allclose(normalized.median(0).values, torch.zeros(3), atol=0.05)
    rewards = torch.as_tensor(data.rewards)
    normalized_rewards = dwm.normalize_rewards(model, rewards)
    assert math.isclose(normalized_rewards.min().item(), -1) and math.isclose(
        normalized_rewards.max().item(), 1
    )
    assert torch.allclose(model.unnormalize_rewards(normalized_rewards), rewards, atol=1e-5)


# --- diffusion math ---


def test_cosine_schedule_matches_closed_form():
    steps, s = 5, 0.008
    alpha_bar = dwm.cosine_schedule(steps)

    def f(t):
        return math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2

    assert alpha_bar[0] == 1.0
    for k in range(1, steps):
        assert math.isclose(alpha_bar[k].item(), f(k) / f(0), rel_tol=1e-12)
    # f(K) is ~0, so beta_K = 1 - f(K)/f(K-1) is clipped at 0.999
    assert math.isclose(
        alpha_bar[steps].item(), alpha_bar[steps - 1].item() * (1 - 0.999), rel_tol=1e-9
    )


def test_posterior_matches_bayes_rule():
    alpha_bar = dwm.cosine_schedule(5)
    x_k, x0 = (
        torch.tensor([0.3, -1.2], dtype=torch.float64),
        torch.tensor([0.5, 0.1], dtype=torch.float64),
    )
    for k in range(2, 6):
        mean, std = dwm.posterior(x_k, x0, alpha_bar[k], alpha_bar[k - 1])
        # product of q(x_{k-1} | x0) = N(sqrt(abar_{k-1}) x0, 1 - abar_{k-1}) and q(x_k | x_{k-1})
        beta = 1 - alpha_bar[k] / alpha_bar[k - 1]
        precision = 1 / (1 - alpha_bar[k - 1]) + (1 - beta) / beta
        expected_mean = (
            alpha_bar[k - 1].sqrt() * x0 / (1 - alpha_bar[k - 1]) + (1 - beta).sqrt() * x_k / beta
        ) / precision
        assert torch.allclose(mean, expected_mean) and math.isclose(
            std.item(), precision.rsqrt().item()
        )
    # the last step goes to alpha_bar = 1: the posterior is x0 itself, without noise
    mean, std = dwm.posterior(x_k, x0, alpha_bar[1], torch.tensor(1.0, dtype=torch.float64))
    assert torch.allclose(mean, x0) and std == 0


def test_stride_schedule_is_equally_spaced_and_ends_at_k():
    assert dwm.stride_schedule(5, 3) == [(5, 3), (3, 1), (1, 0)]
    assert dwm.stride_schedule(5, 5) == [
        (5, 4),
        (4, 3),
        (3, 2),
        (2, 1),
        (1, 0),
    ]  # N = K: the full reverse process
    assert dwm.stride_schedule(5, 1) == [(5, 0)]


def make_model(seed=0):
    torch.manual_seed(seed)
    model = dwm.DiffusionWorldModel(tiny_config())
    model.state_quantiles.copy_(torch.linspace(-2, 2, 11).expand(3, -1))
    model.reward_range.copy_(torch.tensor([-1.0, 3.0]))
    return model.eval()


def count_calls(model):
    calls = []
    model.unet.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    return calls


def test_inpainting_keeps_state_and_action_exact():
    model = make_model()
    states, actions = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    known = model.known_values(model.normalize_states(states), actions)
    x = dwm.denoise(
        model,
        known,
        actions,
        torch.full((6,), 0.7),
        guidance=1.2,
        sampling_steps=3,
        temperature=0.5,
    )
    assert x.shape == (6, 4, 3 + 2 + 2)
    assert torch.equal(x[:, 0, :5], known[:, 0, :5])  # s_t (normalized) and a_t
    assert torch.equal(x[:, 1:, 3:5], torch.zeros(6, 3, 2))  # future actions are not modelled
    futures = dwm.sample_futures(model, states, actions, torch.full((6,), 0.7), guidance=1.2)
    assert torch.equal(futures.states[:, 0], states)
    assert (
        futures.states.shape == (6, 4, 3)
        and futures.rewards.shape == (6, 4)
        and futures.terminals.shape == (6, 4)
    )
    assert futures.terminals.dtype == torch.bool


def test_stride_sampling_calls_the_network_n_times_with_both_conditions_batched():
    model = make_model()
    calls = count_calls(model)
    dwm.sample_futures(
        model, torch.randn(5, 3), torch.zeros(5, 2), torch.zeros(5), guidance=1.2, sampling_steps=3
    )
    assert calls == [
        10,
        10,
        10,
    ]  # N = 3 calls, each with the conditional and null halves of the batch


def test_guidance_one_is_the_conditional_prediction():
    model = make_model()
    states, actions, rtg = torch.randn(4, 3), torch.zeros(4, 2), torch.full((4,), 0.5)

    def sample(guidance, corrupt_null):
        handle = None
        if corrupt_null:  # replace the null-condition half of every prediction with something else
            handle = model.unet.register_forward_hook(
                lambda m, i, out: torch.cat([out.chunk(2)[0], out.chunk(2)[1] + 5])
            )
        torch.manual_seed(1)
        x = dwm.denoise(
            model,
            model.known_values(model.normalize_states(states), actions),
            actions,
            rtg,
            guidance,
            3,
            0.5,
        )
        if handle:
            handle.remove()
        return x

    assert torch.equal(sample(1.0, False), sample(1.0, True))
    assert not torch.allclose(sample(1.2, False), sample(1.2, True))


def test_terminal_flag_is_absorbing_and_outputs_are_in_dataset_units(monkeypatch):
    model = make_model()
    states = torch.randn(2, 3)
    x = model.known_values(model.normalize_states(states), torch.zeros(2, 2))
    x[:, :, -1] = torch.tensor(
        [[-1.0, 1.0, -1.0, -1.0], [-1.0, -1.0, -1.0, 1.0]]
    )  # the flag channel d
    x[:, :, -2] = 0.0  # normalized reward 0 is the middle of the reward range [-1, 3]
    x[:, 1:, :3] = 1.0  # normalized state 1 is the top quantile, 2
    monkeypatch.setattr(dwm, "denoise", lambda *args: x)
    futures = dwm.sample_futures(model, states, torch.zeros(2, 2), torch.zeros(2), guidance=1.2)
    assert futures.terminals.tolist() == [[False, True, True, True], [False, False, False, True]]
    assert torch.allclose(futures.rewards, torch.ones(2, 4))
    assert torch.allclose(futures.states[:, 1:], torch.full((2, 3, 3), 2.0))


def real_training_batch(hopper_file, model, batch_size=32):
    """x0, RTG and (s_t, a_t) in dataset units of real windows, as the training loop of train_dwm.py draws them."""
    data = dwm.load_dataset("hopper-medium-v2", str(hopper_file), "unused", "Hopper-v4")
    windows = dwm.build_windows(data, model.horizon, 0.99)
    dwm.fit_normalizers(model, windows)
    rows, rtg_rows = dwm.window_tensors(model, windows, torch.device("cpu"))
    starts = torch.as_tensor(windows.starts[:batch_size])
    x0 = rows[starts[:, None] + torch.arange(model.horizon)]
    return (
        x0,
        rtg_rows[starts],
        torch.as_tensor(windows.states[starts]),
        torch.as_tensor(windows.actions[starts]),
    )


@pytest.mark.parametrize("prediction", ["epsilon", "x0"])
def test_training_shows_the_network_what_sampling_shows_it(hopper_file, prediction):
    """The known entries of the U-Net's input in a training step equal those of sampling for the same (s_t, a_t).

    The first landed version inpainted the true future actions of the data in training and zeros at sampling.
    """
    model = dwm.DiffusionWorldModel(
        tiny_config(obs_dim=11, act_dim=3, horizon=8, prediction=prediction)
    )
    x0, rtg, states, actions = real_training_batch(hopper_file, model)
    assert x0[:, 1:, 11:14].abs().sum() > 0  # the data's future actions are there to leak
    inputs = []
    handle = model.unet.register_forward_hook(lambda module, args, output: inputs.append(args))
    dwm.diffusion_loss(model, x0, rtg, p_uncond=0.25)
    dwm.sample_futures(model, states, actions, rtg, guidance=1.2, sampling_steps=3)
    handle.remove()
    (train_x, _, _, train_action, _), (sample_x, _, _, sample_action, _) = inputs[0], inputs[1]
    sample_x, sample_action = (
        sample_x[: len(states)],
        sample_action[: len(states)],
    )  # the conditional half
    assert torch.allclose(train_x[:, model.known], sample_x[:, model.known], atol=1e-6)
    assert torch.equal(
        train_x[:, 1:, 11:14], torch.zeros(len(states), 7, 3)
    )  # no future action of the data
    assert torch.equal(train_action, sample_action)


@pytest.mark.parametrize("state_normalizer", ["cdf", "gaussian"])
@pytest.mark.parametrize("prediction", ["epsilon", "x0"])
def test_x0_estimate_inverts_the_regression_target(prediction, state_normalizer):
    """A perfect network (its output the regression target) gives back x0 from x_k at every diffusion step."""
    model = dwm.DiffusionWorldModel(
        tiny_config(prediction=prediction, state_normalizer=state_normalizer)
    )
    model.x0_low.fill_(-10)
    model.x0_high.fill_(10)
    x0, noise = torch.rand(6, 4, 7) * 2 - 1, torch.randn(6, 4, 7)
    for k in range(1, 6):
        alpha_bar = model.alpha_bar[k]
        x_k = alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise
        estimate = model.estimate_x0(x_k, dwm.regression_target(model, x0, noise), alpha_bar)
        assert torch.allclose(
            estimate, x0, atol=2e-3 if prediction == "epsilon" and k == 5 else 1e-5
        )
    model.x0_low.fill_(-1)
    model.x0_high.fill_(0.5)
    clipped = model.estimate_x0(x_k, dwm.regression_target(model, x0, noise), alpha_bar)
    assert clipped.min() >= -1 and clipped.max() <= 0.5


def test_gaussian_state_normalizer_round_trips():
    model = dwm.DiffusionWorldModel(tiny_config(state_normalizer="gaussian"))
    data = toy_dataset([np.ones(40)], [False])
    data = data._replace(
        observations=(np.random.default_rng(0).normal(size=(40, 3)) * [1, 10, 0.1] + 5).astype(
            np.float32
        )
    )
    dwm.fit_normalizers(model, dwm.build_windows(data, horizon=4, gamma=0.99))
    states = torch.as_tensor(data.observations)
    normalized = model.normalize_states(states)
    assert torch.allclose(normalized.mean(0), torch.zeros(3), atol=1e-5)
    assert torch.allclose(normalized.std(0, unbiased=False), torch.ones(3), atol=0.05)
    assert torch.allclose(model.unnormalize_states(normalized), states, atol=1e-4)
    assert torch.allclose(
        model.x0_low[:3], normalized.min(0).values
    )  # the wider clip: the data's own range
    assert torch.allclose(model.x0_high[:3], normalized.max(0).values)


def test_diffusion_loss_ignores_known_entries():
    model = make_model()
    x0 = torch.rand(8, 4, 7) * 2 - 1
    torch.manual_seed(3)
    loss = dwm.diffusion_loss(model, x0, torch.zeros(8), p_uncond=0.25)
    # predictions at the known entries (s_t, a_t, future actions) do not enter the loss ...
    handle = model.unet.register_forward_hook(lambda m, i, out: out + 100 * model.known)
    torch.manual_seed(3)
    assert torch.equal(dwm.diffusion_loss(model, x0, torch.zeros(8), p_uncond=0.25), loss)
    handle.remove()
    # ... and those at every other entry do
    handle = model.unet.register_forward_hook(lambda m, i, out: out + 100 * ~model.known)
    torch.manual_seed(3)
    assert dwm.diffusion_loss(model, x0, torch.zeros(8), p_uncond=0.25) > loss + 1000
    handle.remove()


# --- the real CLI ---


def test_cli_writes_a_checkpoint_that_loads_and_samples(dwm_checkpoint, hopper_file):
    data = dwm.load_dataset("hopper-medium-v2", str(hopper_file), "unused", None)
    model = dwm.load_dwm_checkpoint(dwm_checkpoint, data, torch.device("cpu"))
    assert model.config["dataset"] == "hopper-tiny-v2" and model.horizon == 8
    assert model.config["rtg_scale"] == 400.0 and len(model.config["heldout_episodes"]) > 0
    states, actions = torch.as_tensor(data.observations[:16]), torch.as_tensor(data.actions[:16])
    futures = dwm.sample_futures(model, states, actions, torch.full((16,), 0.7), guidance=1.2)
    assert futures.states.shape == (16, 8, 11) and futures.rewards.shape == (16, 8)
    assert torch.isfinite(futures.states).all() and torch.isfinite(futures.rewards).all()
    # sampled states stay inside the range of the data (the CDF normalizer's inverse)
    highest = np.maximum(data.observations.max(0), data.next_observations.max(0))
    assert (futures.states[:, 1:] <= torch.as_tensor(highest) + 1e-4).all()


@pytest.mark.xdist_group("beside-models")  # it writes beside the shared DWM (conftest's made_once)
def test_prediction_error_writes_per_step_mse(dwm_checkpoint, hopper_file):
    result = run_script(
        "train_dwm.py", "--dataset-path", hopper_file, "--output-dir", dwm_checkpoint.parents[1],
        "--prediction-error", "--prediction-windows", "20",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(dwm_checkpoint.with_suffix(".prediction_error.json").read_text())
    assert report["steps"] == list(range(1, 9)) and report["windows"] == 20
    assert len(report["observation_mse"]) == 8 and len(report["reward_mse"]) == 8
    assert report["observation_mse"][0] == 0.0  # step 1 is the given s_t
    assert all(value > 0 for value in report["observation_mse"][1:])
    assert "observation MSE" in result.stdout


def test_resume_continues_exactly_like_an_uninterrupted_run(hopper_file, tmp_path):
    common = [
        "--dataset-path",
        hopper_file,
        "--preset",
        "small",
        "--log-every",
        "10",
        "--checkpoint-every",
        "10",
    ]
    common += ["--ema-start", "10"]
    straight = run_script(
        "train_dwm.py", *common, "--output-dir", tmp_path / "a", "--num-iterations", "30"
    )
    assert straight.returncode == 0, straight.stderr
    first = run_script(
        "train_dwm.py", *common, "--output-dir", tmp_path / "b", "--num-iterations", "20"
    )
    assert first.returncode == 0, first.stderr
    resumed = run_script(
        "train_dwm.py",
        *common,
        "--output-dir",
        tmp_path / "b",
        "--num-iterations",
        "30",
        "--resume",
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from iteration 20" in resumed.stdout
    a = torch.load(tmp_path / "a" / "dwm" / "hopper-tiny-v2.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "dwm" / "hopper-tiny-v2.pt", weights_only=True)
    assert a["iteration"] == b["iteration"] == 30
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key


def test_nan_loss_stops_with_the_iteration(hopper_file, tmp_path):
    result = run_script(
        "train_dwm.py", "--dataset-path", hopper_file, "--preset", "small", "--output-dir", tmp_path,
        "--num-iterations", "40", "--log-every", "10", "--learning-rate", "1e30",
    )  # fmt: skip
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "error: diffusion loss is nan at iteration" in result.stderr.strip().splitlines()[-1]


# --- one-line errors ---


def expect_error(match, function, *args):
    with pytest.raises(SystemExit, match=match) as error:
        function(*args)
    assert "\n" not in str(error.value.code)


def test_unknown_dataset_name_lists_the_valid_ones():
    expect_error(
        "unknown dataset 'hopper-mediun-v2'.*hopper-medium-replay-v2",
        dwm.load_dataset,
        "hopper-mediun-v2",
        None,
        "x",
        None,
    )


def test_missing_file(tmp_path):
    expect_error(
        "no dataset file at",
        dwm.load_dataset,
        "hopper-medium-v2",
        str(tmp_path / "none.hdf5"),
        "x",
        None,
    )


def test_missing_key(tmp_path, hopper_file):
    path = tmp_path / "broken.hdf5"
    with h5py.File(hopper_file) as source, h5py.File(path, "w") as target:
        for key in ("observations", "actions", "rewards", "next_observations", "terminals"):
            target.create_dataset(key, data=source[key][()])
    expect_error(
        "has no array 'timeouts'", dwm.load_dataset, "hopper-medium-v2", str(path), "x", None
    )


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "text.hdf5"
    path.write_text("not hdf5")
    expect_error(
        "cannot read .* as HDF5", dwm.load_dataset, "hopper-medium-v2", str(path), "x", None
    )


def test_nan_in_the_data(tmp_path, hopper_file):
    path = tmp_path / "nan.hdf5"
    with h5py.File(hopper_file) as source, h5py.File(path, "w") as target:
        for key in dwm.D4RL_KEYS:
            values = source[key][()]
            if key == "rewards":
                values[7] = np.nan
            target.create_dataset(key, data=values)
    expect_error(
        "rewards holds NaN or inf", dwm.load_dataset, "hopper-medium-v2", str(path), "x", None
    )


def test_eval_env_of_other_sizes(hopper_file):
    expect_error(
        r"HalfCheetah-v4 has \(obs, act\) sizes \(17, 6\)",
        dwm.load_dataset,
        "x",
        str(hopper_file),
        "x",
        "HalfCheetah-v4",
    )
    expect_error(
        "--eval-env Ant-v4 is not one of", dwm.load_dataset, "x", str(hopper_file), "x", "Ant-v4"
    )


def test_download_failure_says_where_to_put_the_file(tmp_path, monkeypatch):
    monkeypatch.setattr(dwm, "D4RL_URL", "http://127.0.0.1:9/{file}")
    expect_error(
        f"put the file at {tmp_path}/hopper_medium_replay-v2.hdf5",
        dwm.load_dataset,
        "hopper-medium-replay-v2",
        None,
        str(tmp_path),
        None,
    )
    assert list(tmp_path.iterdir()) == []  # no half-written file left behind


def test_a_mirror_in_d4rl_url_serves_d4rl_s_files(hopper_file, tmp_path, monkeypatch):
    """D4RL_URL, a template whose {file} stands for D4RL's own path, replaces D4RL's server: a run
    downloads hopper-medium-v2 through a file:// mirror into --data-dir and trains on it."""
    mirror = tmp_path / "mirror" / "gym_mujoco_v2" / "hopper_medium-v2.hdf5"
    mirror.parent.mkdir(parents=True)
    mirror.write_bytes(hopper_file.read_bytes())
    monkeypatch.setenv("D4RL_URL", f"file://{tmp_path}/mirror/{{file}}")
    result = run_script(
        "train_dwm.py", "--env", "hopper-medium-v2", "--data-dir", tmp_path / "cache",
        "--output-dir", tmp_path / "runs", "--preset", "small", "--sequence-length", "4",
        "--num-iterations", "2",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"file://{mirror}" in result.stdout  # the download's progress names the mirror
    assert (tmp_path / "cache" / "hopper_medium-v2.hdf5").read_bytes() == mirror.read_bytes()
    assert (tmp_path / "runs" / "dwm" / "hopper-medium-v2.pt").exists()


def test_checkpoint_for_another_dataset_or_dimensions(dwm_checkpoint, hopper_file, tmp_path):
    data = dwm.load_dataset("hopper-medium-v2", str(hopper_file), "unused", None)
    cpu = torch.device("cpu")
    expect_error(
        "trained on 'hopper-tiny-v2', not 'walker'",
        dwm.load_dwm_checkpoint,
        dwm_checkpoint,
        data._replace(name="walker"),
        cpu,
    )
    wider = data._replace(observations=np.zeros((10, 12), np.float32))
    expect_error(
        r"has \(obs, act\) sizes \(11, 3\), the data \(12, 3\)",
        dwm.load_dwm_checkpoint,
        dwm_checkpoint,
        wider,
        cpu,
    )
    expect_error(
        "no DWM checkpoint at .*python train_dwm.py --dataset-path .*hopper-tiny-v2.hdf5 --eval-env Hopper-v4",
        dwm.load_dwm_checkpoint,
        tmp_path / "none.pt",
        data,
        cpu,
    )
    (tmp_path / "junk.pt").write_text("junk")
    expect_error(
        "is not a DWM checkpoint", dwm.load_dwm_checkpoint, tmp_path / "junk.pt", data, cpu
    )
    expect_error(
        "is the training state of --resume, not the DWM",
        dwm.load_dwm_checkpoint,
        dwm_checkpoint.with_suffix(".resume.pt"),
        data,
        cpu,
    )


def test_cli_errors_are_one_line(hopper_file, tmp_path):
    result = run_script(
        "train_dwm.py", "--dataset-path", hopper_file, "--output-dir", tmp_path, "--resume"
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith("error: --resume but no training state at")
    )
    result = run_script("train_dwm.py", "--env", "hopper-medium-v3")
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith("error: unknown dataset 'hopper-medium-v3'")
    )
