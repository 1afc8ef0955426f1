"""benchmarks/prediction_error.py: the three models on the DWM's held-out windows end to end, and its refusals."""

import json
import shutil

import pytest
import torch
from conftest import run_script
from test_bad_input import SAMPLER, run_in_process

from benchmarks import prediction_error

SCRIPT = "benchmarks/prediction_error.py"
# these tests write their studies beside the session's shared models (conftest's made_once)
pytestmark = pytest.mark.xdist_group("beside-models")


def test_the_models_share_the_dwm_windows_and_report_draws_them(
    hopper_file, dwm_checkpoint, onestep_checkpoint, transformer_checkpoint, tmp_path
):
    result = run_script(
        "train_dwm.py", "--dataset-path", hopper_file, "--checkpoint", dwm_checkpoint, "--prediction-error",
        "--prediction-windows", "20",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    dwm_windows = json.loads(dwm_checkpoint.with_suffix(".prediction_error.json").read_text())[
        "window_starts"
    ]
    models = ["--dwm-checkpoint", dwm_checkpoint, "--onestep-checkpoint", onestep_checkpoint]
    models += ["--transformer-checkpoint", transformer_checkpoint]
    result = run_script(
        SCRIPT, "--dataset-path", hopper_file, *models, "--prediction-windows", "20"
    )
    assert result.returncode == 0, result.stderr
    assert "one-step obs" in result.stdout and "Transformer per-step MSE on 20" in result.stdout

    onestep = json.loads(onestep_checkpoint.with_suffix(".study.json").read_text())
    assert onestep["steps"] == list(range(1, 9)) and onestep["windows"] == 20
    assert onestep["window_starts"] == dwm_windows
    assert (onestep["dwm_checkpoint"], onestep["model_checkpoint"]) == (
        str(dwm_checkpoint),
        str(onestep_checkpoint),
    )
    for model in ("one_step", "dwm"):
        curves = onestep[model]
        assert (
            len(curves["observation_mse"])
            == len(curves["reward_mse"])
            == len(curves["observation_mse_std"])
            == 8
        )
        assert (
            curves["observation_mse"][0] == 0.0 and curves["observation_mse"][-1] > 0
        )  # given s_t, then predicted
    assert onestep_checkpoint.with_suffix(".study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    transformer = json.loads(transformer_checkpoint.with_suffix(".study.json").read_text())
    assert transformer["window_starts"] == dwm_windows and transformer["windows"] == 20
    assert transformer["model_checkpoint"] == str(transformer_checkpoint)
    curves = transformer["transformer"]
    assert transformer["steps"] == list(range(1, 9))
    assert len(curves["observation_mse"]) == len(curves["reward_mse"]) == 8
    assert curves["observation_mse"][0] == 0.0 and curves["observation_mse"][-1] > 0

    # each study starts from --seed alone: the Transformer's numbers without the one-step model are the same
    result = run_script(
        SCRIPT, "--dataset-path", hopper_file, "--dwm-checkpoint", dwm_checkpoint, "--transformer-checkpoint",
        transformer_checkpoint, "--prediction-windows", "20",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(transformer_checkpoint.with_suffix(".study.json").read_text()) == transformer
    assert "one-step obs" not in result.stdout

    # benchmarks/report.py reads the files as they are written and sees the three models on the same windows
    for name, checkpoint in (
        ("onestep", onestep_checkpoint),
        ("transformer", transformer_checkpoint),
    ):
        shutil.copy(checkpoint.with_suffix(".study.json"), tmp_path / f"{name}.study.json")
    result = run_script("benchmarks/report.py", tmp_path)
    assert result.returncode == 0, result.stderr
    report = (tmp_path / "report.md").read_text()
    assert "all on the same 20 held-out windows" in report and "| Transformer | 0 |" in report


@pytest.fixture(scope="module")
def places(tmp_path_factory, dwm_checkpoint, onestep_checkpoint, transformer_checkpoint):
    """The cases' files: the three checkpoints, each also without its held-out episodes, and a plain file."""
    folder = tmp_path_factory.mktemp("prediction_error_refusals")
    (folder / "file.txt").write_text("not a checkpoint\n")
    models = {
        "dwm": dwm_checkpoint,
        "onestep": onestep_checkpoint,
        "transformer": transformer_checkpoint,
    }
    for name, source in models.items():
        checkpoint = torch.load(source, weights_only=False)
        checkpoint["config"]["heldout_episodes"] = []
        torch.save(checkpoint, folder / f"{name}_no_holdout.pt")
    broken = {f"{name}_no_holdout": folder / f"{name}_no_holdout.pt" for name in models}
    return broken | models | {"file": folder / "file.txt", "folder": folder}


REFUSALS = [
    (["--onestep-checkpoint", "{onestep}", *flags], message) for flags, message in SAMPLER
] + [
    (["--onestep-checkpoint", "{onestep}", "--seed=-1"], "--seed must be in [0, inf), got -1"),
    (
        ["--sampling-steps", "6", "--onestep-checkpoint", "{onestep}"],
        "--sampling-steps must be at most the DWM's K",
    ),
    ([], "name a model to compare with the DWM"),
    (
        ["--dwm-checkpoint", "{folder}/none.pt", "--onestep-checkpoint", "{onestep}"],
        "none.pt is not a file",
    ),
    (["--onestep-checkpoint", "{folder}"], "--onestep-checkpoint {folder} is not a file"),
    (
        ["--transformer-checkpoint", "{folder}/none.pt"],
        "--transformer-checkpoint {folder}/none.pt is not a file",
    ),
    (
        ["--dwm-checkpoint", "{dwm_no_holdout}", "--onestep-checkpoint", "{onestep}"],
        "holds out no episode to study",
    ),
    (["--onestep-checkpoint", "{file}"], "is not a one-step model checkpoint"),
    (["--transformer-checkpoint", "{file}"], "is not a Transformer checkpoint"),
    (["--onestep-checkpoint", "{onestep_no_holdout}"], "the one-step model and the DWM"),
    (["--transformer-checkpoint", "{transformer_no_holdout}"], "the Transformer and the DWM"),
]


@pytest.mark.parametrize(
    ("flags", "message"), REFUSALS, ids=[" ".join(flags) for flags, _ in REFUSALS]
)
def test_a_bad_input_is_one_line_with_nothing_written(flags, message, places, hopper_file, capsys):
    folders = {
        places["folder"],
        places["onestep"].parent,
        places["transformer"].parent,
        places["dwm"].parent,
    }
    before = sorted(path for folder in folders for path in folder.iterdir())
    argv = ["--dataset-path", str(hopper_file), "--dwm-checkpoint", str(places["dwm"])]
    code, printed = run_in_process(SCRIPT, argv + [flag.format(**places) for flag in flags], capsys)
    assert "Traceback" not in printed
    assert isinstance(code, str) and "\n" not in code and code.startswith("error: "), code
    assert message.format(**places) in code, code
    assert sorted(path for folder in folders for path in folder.iterdir()) == before


def test_a_shorter_dwm_is_measured_on_the_first_steps_of_the_same_windows(
    hopper_file, dwm_checkpoint, onestep_checkpoint, tmp_path
):
    """The long-horizon study's figure: a T = 8 DWM's 8 steps beside a longer one's and the one-step
    model's, on the same windows; the other two curves are those of the study without it."""
    short = tmp_path / "short.pt"  # T = 4, the same held-out episodes (the same --holdout-fraction)
    result = run_script("train_dwm.py", "--dataset-path", hopper_file, "--eval-env", "Hopper-v4",
                        "--preset", "small", "--num-iterations", "5", "--sequence-length", "4",
                        "--holdout-fraction", "0.2", "--checkpoint", short, "--output-dir", tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    models = ["--dwm-checkpoint", dwm_checkpoint, "--onestep-checkpoint", onestep_checkpoint]
    studies = []
    for extra in ([], ["--short-dwm-checkpoint", short]):
        result = run_script(SCRIPT, "--dataset-path", hopper_file, *models, *extra,
                            "--prediction-windows", "10")  # fmt: skip
        assert result.returncode == 0, result.stderr
        studies.append(json.loads(onestep_checkpoint.with_suffix(".study.json").read_text()))
    alone, beside = studies
    assert (beside["one_step"], beside["dwm"]) == (alone["one_step"], alone["dwm"])
    curves = beside["dwm_short"]
    assert curves["T"] == 4 and len(curves["observation_mse"]) == len(curves["reward_mse"]) == 4
    assert curves["observation_mse"][0] == 0.0 and curves["observation_mse"][-1] > 0
    assert beside["short_dwm_checkpoint"] == str(short) and "dwm_short" not in alone
    result = run_script(SCRIPT, "--dataset-path", hopper_file, "--dwm-checkpoint", short,
                        "--onestep-checkpoint", onestep_checkpoint, "--short-dwm-checkpoint",
                        dwm_checkpoint)  # fmt: skip
    assert result.returncode == 1
    assert result.stderr.strip() == (
        "error: --short-dwm-checkpoint has T = 8, not below the DWM's 4"
    )


def test_the_dwm_is_required(hopper_file, places, capsys):
    code, printed = run_in_process(
        SCRIPT, ["--dataset-path", str(hopper_file), "--onestep-checkpoint", "x.pt"], capsys
    )
    assert (
        code == 2 and "--dwm-checkpoint" in printed
    )  # tyro's usage error for a missing required flag


def test_the_curves_give_the_typical_window_beside_the_mean():
    # three windows of one step, one observation dimension: squared errors 0, 1 and 100 (one outlier)
    states = torch.tensor([[[0.0]], [[1.0]], [[10.0]]])
    rewards = torch.tensor([[0.0], [2.0], [3.0]])
    curves = prediction_error.mse_curves(states, rewards, torch.zeros(3, 1, 1), torch.zeros(3, 1))
    assert curves["observation_mse"] == pytest.approx([101 / 3])  # the outlier carries the mean
    assert curves["observation_mse_median"] == [1.0]  # ... but not the median
    assert curves["observation_mse_windows"] == [[0.0], [1.0], [100.0]]
    assert curves["reward_mse"] == pytest.approx([13 / 3]) and curves["reward_mse_median"] == [4.0]
