"""transformer_mve.py: causality, what the Transformer sees, its rollout, the targets it shares, the CLI."""

import numpy as np
import pytest
import torch
from conftest import run_rl_script, run_script

import dwm_iql
import dwm_pql
import dwm_td3bc
import transformer_mve

CONFIG = {
    "dataset": "toy", "obs_dim": 3, "act_dim": 2, "sequence_length": 6, "embed_dim": 16, "layers": 2, "heads": 4,
    "dropout": 0.0, "rtg_scale": 10.0, "heldout_episodes": [],
}  # fmt: skip


def toy_model() -> transformer_mve.TransformerWorldModel:
    torch.manual_seed(0)
    return transformer_mve.TransformerWorldModel(CONFIG).eval()


def toy_inputs(batch: int = 4, length: int = 6) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    return {
        "rtg": torch.randn(batch, length, generator=generator),
        "states": torch.randn(batch, length, 3, generator=generator),
        "first_action": torch.randn(batch, 2, generator=generator),
        "rewards": torch.randn(batch, length, generator=generator),
        "terminated": torch.zeros(batch, length),
    }


def test_the_prediction_at_step_h_sees_nothing_after_the_action_of_step_h():
    model, inputs = toy_model(), toy_inputs()
    reference = model(**inputs)
    for h in range(5):
        changed = {name: value.clone() for name, value in inputs.items()}
        changed["rewards"][:, h:] += 5.0  # r_{t+h} comes after a_{t+h}'s token
        changed["terminated"][:, h:] = 1.0
        changed["rtg"][:, h + 1 :] += 5.0
        changed["states"][:, h + 1 :] += 5.0
        outputs = model(**changed)
        for before, after in zip(reference, outputs):
            assert torch.allclose(
                before[:, : h + 1], after[:, : h + 1], atol=1e-5
            )  # steps up to h: unchanged
            assert not torch.allclose(
                before[:, h + 1 :], after[:, h + 1 :], atol=1e-3
            )  # later steps see it
    moved = {**inputs, "states": inputs["states"] + 1.0}
    assert not torch.allclose(model(**moved)[0][:, 0], reference[0][:, 0])  # step 0 does read s_t


def window(batch: int = 4) -> dict[str, torch.Tensor]:
    inputs = toy_inputs(batch)
    actions = torch.randn(batch, 6, 2, generator=torch.Generator().manual_seed(2))
    return {"rtg": inputs["rtg"], "states": inputs["states"], "actions": actions, "rewards": inputs["rewards"],
            "terminated": inputs["terminated"].bool()}  # fmt: skip


def test_training_never_sees_a_future_action_but_sees_the_first():
    model = toy_model()
    batch = window()
    loss = transformer_mve.world_model_loss(model, batch)
    future_changed = {**batch, "actions": batch["actions"].clone()}
    future_changed["actions"][:, 1:] = torch.randn(4, 5, 2) * 10
    assert torch.allclose(transformer_mve.world_model_loss(model, future_changed), loss)
    first_changed = {**batch, "actions": batch["actions"].clone()}
    first_changed["actions"][:, 0] += 3.0
    assert not torch.allclose(transformer_mve.world_model_loss(model, first_changed), loss)


class ScriptedModel(transformer_mve.TransformerWorldModel):
    """The real module with its network replaced by fixed predictions: every step moves each state entry by +0.5
    (standardized) with reward 1 (standardized), nearly without noise; the terminal logit follows `logits`."""

    def __init__(self, logits: list[float]):
        super().__init__(CONFIG)
        self.logits, self.calls = torch.tensor(logits), []
        self.state_std.fill_(2.0)
        self.reward_mean.fill_(1.0)
        self.reward_std.fill_(3.0)  # reward 1 standardized is 4 in dataset units

    def forward(self, rtg, states, first_action, rewards, terminated):
        self.calls.append(
            {"rtg": rtg.clone(), "rewards": rewards.clone(), "terminated": terminated.clone()}
        )
        batch, length = rtg.shape
        mean = torch.cat([torch.full((batch, length, 3), 0.5), torch.ones(batch, length, 1)], -1)
        return mean, torch.full_like(mean, -30.0), self.logits[:length].expand(batch, length)


def test_rollout_length_terminals_and_rtg_follow_its_own_samples():
    model = ScriptedModel(
        [-5.0, 5.0, -5.0, -5.0, -5.0, -5.0]
    )  # d = 1 at step 1 only: terminal stays terminal
    states, actions = torch.zeros(2, 3), torch.zeros(2, 2)
    futures = transformer_mve.sample_futures(
        model, states, actions, torch.full((2,), 2.0), horizon=4
    )
    assert (
        futures.states.shape == (2, 5, 3)
        and futures.rewards.shape == (2, 4)
        and futures.terminals.shape == (2, 4)
    )
    assert len(model.calls) == 4  # one call per step: autoregressive
    assert torch.allclose(
        futures.states[0, :, 0], torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0])
    )  # +0.5 std of 2
    assert torch.allclose(futures.rewards, torch.full((2, 4), 4.0))
    assert futures.terminals[0].tolist() == [False, True, True, True]
    # the inputs of the last call: R drops by r / scale = 0.4 a step (DT), its own rewards and flags fed back
    last = model.calls[-1]
    assert torch.allclose(last["rtg"][0], torch.tensor([2.0, 1.6, 1.2, 0.8]))
    assert torch.allclose(last["rewards"][0, :3], torch.ones(3)) and last["terminated"][
        0, :3
    ].tolist() == [0, 1, 1]
    # Diff-MVE stops at the terminal: y = r_t + gamma r_{t+1} = 4 + 0.5 * 4, whatever the bootstrap
    continues = 1.0 - futures.terminals.float()
    target = transformer_mve.diffusion_mve_target(
        futures.rewards, continues, torch.full((2,), 100.0), gamma=0.5
    )
    assert torch.allclose(target, torch.full((2,), 6.0))


def test_the_rollout_rtg_is_the_rtg_the_model_trains_on(hopper_file):
    dataset = transformer_mve.load_dataset("hopper-tiny-v2", str(hopper_file), "", "Hopper-v4")
    windows = transformer_mve.build_windows(dataset, 8, gamma=1.0)
    scale = transformer_mve.TASKS["hopper"]["rtg_scale"]
    # every step and its successor inside one episode: the first T - 1 rows of the windows that fit in one
    rows = np.unique(windows.starts[windows.inside][:, None] + np.arange(7))
    following = transformer_mve.next_rtg(
        torch.as_tensor(windows.rtg[rows]), torch.as_tensor(windows.rewards[rows]), scale
    )
    assert len(rows) > 1000
    assert torch.allclose(following, torch.as_tensor(windows.rtg[rows + 1]), atol=1e-5)


def test_the_targets_are_the_dwm_scripts_targets():
    generator = torch.Generator().manual_seed(3)
    rewards, values = torch.randn(5, 4, generator=generator), torch.randn(5, 4, generator=generator)
    continues = (torch.rand(5, 4, generator=generator) > 0.3).float()
    assert torch.equal(
        transformer_mve.diffusion_mve_target(rewards, continues, values[:, -1], 0.9),
        dwm_td3bc.diffusion_mve_target(rewards, continues, values[:, -1], 0.9),
    )
    assert torch.equal(
        transformer_mve.lambda_return(rewards, continues, values, 0.9, 0.95),
        dwm_iql.lambda_return(rewards, continues, values, 0.9, 0.95),
    )
    # DWM-PQL's penalty over a window of T = H + 1 steps is the one over H steps and their next states
    window_rewards, window_states = (
        torch.randn(5, 3, 5, generator=generator),
        torch.randn(5, 3, 5, 2),
    )
    window_terminals = torch.cummax(torch.rand(5, 3, 5, generator=generator) > 0.8, dim=2).values
    assert (
        window_terminals[:, :, :3].any() and not window_terminals[:, :, :3].all()
    )  # some futures end early
    assert torch.allclose(
        transformer_mve.penalized_rewards(
            window_rewards[:, :, :4], window_states[:, :, 1:], window_terminals[:, :, :4], 0.1
        ),
        dwm_pql.penalized_rewards(window_rewards, window_states, window_terminals, 0.1),
    )


@pytest.mark.parametrize(
    ("algo", "name"), [("td3bc", "T-TD3BC"), ("iql", "T-IQL"), ("pql", "T-PQL")]
)
def test_cli_end_to_end_for_each_algo(transformer_checkpoint, hopper_file, tmp_path, algo, name):
    results = run_rl_script(
        "transformer_mve.py", hopper_file, tmp_path, "--algo", algo, "--model-checkpoint", transformer_checkpoint,
        "--horizon", "3", "--num-iterations", "60", "--eval-every", "60", "--batch-size", "32",
        *(["--futures-per-pair", "2"] if algo == "pql" else []),
    )  # fmt: skip
    assert results["algorithm"] == name and results["model_checkpoint"] == str(
        transformer_checkpoint
    )
    assert results["config"]["rtg"] == pytest.approx(
        3600 / 400
    )  # DT's target return over the RTG scale


def test_a_missing_model_is_trained_once_and_then_reused(hopper_file, tmp_path):
    flags = [
        "--preset",
        "small",
        "--model-iterations",
        "5",
        "--model-batch-size",
        "8",
        "--warmup-steps",
        "2",
    ]
    flags += [
        "--horizon",
        "1",
        "--num-iterations",
        "20",
        "--eval-every",
        "20",
        "--batch-size",
        "16",
    ]
    run_rl_script("transformer_mve.py", hopper_file, tmp_path / "first", *flags)
    checkpoint = tmp_path / "first" / "transformer" / "hopper-tiny-v2.pt"
    assert checkpoint.exists()
    result = run_script(
        "transformer_mve.py",
        "--dataset-path",
        hopper_file,
        "--output-dir",
        tmp_path / "first",
        "--model-only",
    )
    assert (
        result.returncode == 0
        and "loaded the Transformer" in result.stdout
        and "training" not in result.stdout
    )


def test_checkpoint_of_another_dataset_is_refused(transformer_checkpoint, hopper_file, tmp_path):
    other = tmp_path / "other-tiny-v2.hdf5"
    other.write_bytes(hopper_file.read_bytes())
    result = run_script(
        "transformer_mve.py", "--dataset-path", other, "--model-checkpoint", transformer_checkpoint
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert (
        "was trained on 'hopper-tiny-v2', not 'other-tiny-v2'"
        in result.stderr.strip().splitlines()[-1]
    )
