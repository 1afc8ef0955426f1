"""data_augmentation.py: the transition model's math and units, the augmented buffer, the twins."""

import math

import numpy as np
import pytest
import torch
from conftest import run_rl_script, run_script

import data_augmentation as da
import dwm_td3bc


@pytest.fixture(scope="module")
def dataset(hopper_file):
    return da.load_dataset("", str(hopper_file), "", "Hopper-v4")


def tiny_model(dataset, normalizer: str, prediction: str = "x0", diffusion_steps: int = 5):
    config = {"dataset": dataset.name, "obs_dim": 11, "act_dim": 3, "width": 16, "blocks": 1,
              "prediction": prediction, "state_normalizer": normalizer, "num_quantiles": 101,
              "diffusion_steps": diffusion_steps}  # fmt: skip
    model = da.TransitionDiffusion(config)
    return model, da.fit_normalizers(model, dataset)


def test_the_noise_schedule_is_the_dwms():
    assert torch.equal(da.cosine_schedule(5), dwm_td3bc.cosine_schedule(5))


@pytest.mark.parametrize("normalizer", ["cdf", "gaussian"])
def test_a_transition_goes_to_the_models_space_and_back_unchanged(dataset, normalizer):
    model, rows = tiny_model(dataset, normalizer)
    assert rows.shape == (len(dataset.rewards), 2 * 11 + 3 + 2)
    if normalizer == "cdf":  # every state entry by its marginal CDF, to [-1, 1]
        states = np.concatenate([rows[:, :11], rows[:, 15:26]])
        assert states.min() >= -1 and states.max() <= 1
    assert rows[:, 14].min() == -1 and rows[:, 14].max() == 1  # rewards min-max to [-1, 1]
    assert set(np.unique(rows[:, -1])) == {-1.0, 1.0}  # the terminal flag
    obs, actions, rewards, next_obs, terminals = model.decode(rows)
    assert np.allclose(obs, dataset.observations, atol=1e-4)
    assert np.array_equal(actions, dataset.actions)
    assert np.allclose(rewards, dataset.rewards, atol=1e-4)
    assert np.allclose(next_obs, dataset.next_observations, atol=1e-4)
    assert np.array_equal(terminals, dataset.terminals)


def test_the_clip_range_decodes_to_the_datas_range_in_its_units(dataset):
    """Samples are clipped to the training rows' range per entry: in dataset units, each column of
    s, a, r, s' stays within the data's own minimum and maximum of that column."""
    model, _ = tiny_model(dataset, "cdf")
    low, high = (model.decode(x.numpy()[None]) for x in (model.x0_low, model.x0_high))
    columns = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations)
    for column, lowest, highest in zip(columns, low, high):
        assert np.allclose(lowest[0], column.min(0), atol=1e-4)
        assert np.allclose(highest[0], column.max(0), atol=1e-4)


def test_the_last_sampling_step_returns_the_clipped_x0_estimate(dataset, monkeypatch):
    """At k' = 0 (alpha_bar = 1) the posterior has no noise and its mean is x0 (Eq. A.2)."""
    model, _ = tiny_model(dataset, "cdf")
    constant = torch.linspace(-3, 3, model.dim)
    monkeypatch.setattr(model, "forward", lambda x, k: constant.expand(len(x), -1))
    x = da.sample_rows(model, 7, sampling_steps=3, temperature=0.5)
    assert torch.allclose(x, constant.clamp(model.x0_low, model.x0_high).expand(7, -1), atol=1e-6)


def test_the_noise_reading_of_one_step_by_hand(dataset, monkeypatch):
    """K = N = 1 with a network that predicts zero noise: x0 = x_K / sqrt(alpha_bar_K), clipped."""
    model, _ = tiny_model(dataset, "cdf", prediction="epsilon", diffusion_steps=1)
    monkeypatch.setattr(model, "forward", lambda x, k: torch.zeros_like(x))
    torch.manual_seed(3)
    x_k = torch.randn(5, model.dim)
    torch.manual_seed(3)
    x = da.sample_rows(model, 5, sampling_steps=1, temperature=1.0)
    expected = (x_k / model.alpha_bar[1].sqrt()).clamp(model.x0_low, model.x0_high)
    assert torch.allclose(x, expected)


def test_the_loss_is_zero_for_the_exact_x0_and_the_noise_for_a_zero_output(dataset, monkeypatch):
    model, rows = tiny_model(dataset, "gaussian")
    x0 = torch.as_tensor(rows[:64])
    monkeypatch.setattr(model, "forward", lambda x, k: x0)
    assert da.diffusion_loss(model, x0).item() == 0.0
    model.config["prediction"] = "epsilon"
    monkeypatch.setattr(model, "forward", lambda x, k: torch.zeros_like(x))
    torch.manual_seed(0)
    loss = da.diffusion_loss(model, x0).item()
    torch.manual_seed(0)
    torch.randint(1, 6, (64,))  # the draw of k, then the noise
    assert math.isclose(loss, (torch.randn_like(x0) ** 2).mean().item(), rel_tol=1e-6)


@pytest.fixture(scope="module")
def transition_model(hopper_file, tmp_path_factory):
    """A tiny transition model trained by the real CLI (--model-only)."""
    output_dir = tmp_path_factory.mktemp("da_model")
    result = run_script(
        "data_augmentation.py", "--dataset-path", hopper_file, "--output-dir", output_dir,
        "--preset", "small", "--model-iterations", "200", "--log-every", "100", "--model-only",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "model iteration 200/200" in result.stdout
    path = output_dir / "da" / "hopper-tiny-v2.pt"
    assert path.exists() and not list(output_dir.glob("hopper*"))  # no RL run with --model-only
    return path


def test_a_trained_model_samples_transitions_in_the_datas_units(transition_model, dataset):
    model = da.load_transition_model(transition_model, dataset, torch.device("cpu"))
    torch.manual_seed(0)
    synthetic = da.synthesize(model, 500, da.Args(sample_batch_size=200))
    assert synthetic.observations.shape == (500, 11) and synthetic.actions.shape == (500, 3)
    assert set(synthetic.continues.unique().tolist()) <= {0.0, 1.0}
    for column, real in zip(synthetic[:4], (dataset.observations, dataset.actions,
                                            dataset.rewards, dataset.next_observations)):  # fmt: skip
        assert (column.numpy() >= real.min(0) - 1e-4).all()
        assert (column.numpy() <= real.max(0) + 1e-4).all()
    # a model that learned something: its rewards are near the data's (hopper's alive bonus), and
    # its states are not the sampler's N(0, I) in the data's units
    assert abs(synthetic.rewards.mean().item() - dataset.rewards.mean()) < 0.5
    assert abs(synthetic.observations[:, 0].mean().item() - dataset.observations[:, 0].mean()) < 0.2


def test_the_augmented_buffer_holds_real_and_synthetic_at_the_asked_ratio(
    transition_model, hopper_file, tmp_path
):
    results = run_rl_script(
        "data_augmentation.py", hopper_file, tmp_path / "half", "--model-checkpoint",
        transition_model, "--num-iterations", "100", "--eval-every", "100",
    )  # fmt: skip
    assert results["algorithm"] == "DA-TD3BC" and results["model_checkpoint"] == str(
        transition_model
    )
    assert results["synthetic_size"] == 1500 and results["real_fraction"] == 0.5  # default: 1:1
    results = run_rl_script(
        "data_augmentation.py", hopper_file, tmp_path / "quarter", "--model-checkpoint",
        transition_model, "--algo", "iql", "--synthetic-size", "4500", "--num-iterations", "100",
        "--eval-every", "100",
    )  # fmt: skip
    assert results["algorithm"] == "DA-IQL" and results["real_fraction"] == 1500 / 6000


@pytest.mark.parametrize(
    ("algo", "twin", "twin_flags"),
    [("td3bc", "dwm_td3bc.py", []), ("iql", "dwm_iql.py", ["--lam", "1"])],
)
def test_without_synthetic_data_it_is_the_model_free_twin_to_the_digit(
    algo, twin, twin_flags, hopper_file, tmp_path
):
    """The comparison differs only in the data: with --synthetic-size 0 the learner is the DWM
    script's model-free twin, draw for draw (IQL's twin at lambda = 1, whose one-step target is
    exactly r + gamma V(s'))."""
    flags = ["--num-iterations", "200", "--eval-every", "100"]
    ours = run_rl_script("data_augmentation.py", hopper_file, tmp_path / "da", "--algo", algo,
                         "--synthetic-size", "0", *flags)  # fmt: skip
    theirs = run_rl_script(twin, hopper_file, tmp_path / "twin", "--world-model", "none",
                           *twin_flags, *flags)  # fmt: skip
    assert ours["algorithm"] == theirs["algorithm"] and ours["model_checkpoint"] is None
    assert ours["evaluations"] == theirs["evaluations"]
    assert ours["mean_raw_target"] == theirs["mean_raw_target"]


def test_a_model_of_other_data_is_refused_in_one_line(transition_model, hopper_file, tmp_path):
    other = tmp_path / "other.pt"
    checkpoint = torch.load(transition_model, weights_only=True)
    checkpoint["config"]["dataset"] = "walker2d-medium-v2"
    torch.save(checkpoint, other)
    result = run_script("data_augmentation.py", "--dataset-path", hopper_file, "--model-checkpoint",
                        other, "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 1
    assert result.stderr == (f"error: {other} was trained on 'walker2d-medium-v2', not "
                             "'hopper-tiny-v2'; retrain it\n")  # fmt: skip


def test_the_transition_models_ema_stays_out_of_autograd(dataset):
    """The EMA's update runs under no_grad: otherwise each update joins a graph that grows with the
    training (the EMA's weights then require grad and hold the whole history)."""
    args = da.Args(preset="small", model_iterations=20, model_batch_size=16, log_every=20)
    ema = da.train_transition_model(dataset, args, torch.device("cpu"))
    assert not any(p.requires_grad or p.grad_fn is not None for p in ema.parameters())
