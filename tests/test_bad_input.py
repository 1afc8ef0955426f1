"""Every bad input is one line on stderr and a non-zero exit, before any work, with nothing written.

Each case runs a real script as `__main__` (its own `if __name__ == "__main__":` block, argv and all) inside
this process, so that a case costs the script's start-up and not a new interpreter; a few cases run as real
subprocesses too, to show the exit status and the single line on stderr. A case passes when the script
stops with `error: ...` naming the problem (or, for a value tyro cannot parse, with tyro's own usage error),
raises nothing else, and leaves no file behind.
"""

import dataclasses
import re
import runpy
import sys

import h5py
import numpy as np
import pytest
from conftest import ROOT, run_script

SCRIPTS = ("train_dwm.py", "dwm_td3bc.py", "dwm_iql.py", "dwm_pql.py", "onestep_mve.py", "transformer_mve.py",
           "decision_diffuser.py", "data_augmentation.py", "dwm_iql_relabel.py")  # fmt: skip
KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
TYRO = "tyro"  # the expected message of a value that tyro itself refuses (a choice or a type)

# (flags, a fragment of the one-line error); {file}, {folder}, {checkpoint} and {d4rl} are filled in per case.
COMMON = [
    (["--exp-name", "a/b"], "--exp-name 'a/b' must be a non-empty name"),
    (["--seed=-1"], "--seed must be in [0, 4294967295], got -1"),
    (["--device", "tpu"], TYRO),
    (["--output-dir", "{file}"], "cannot make a folder under"),
    (["--output-dir", "{file}/below"], "cannot make a folder under"),
    (["--data-dir", "{file}"], "cannot make a folder under"),
    (["--dataset-path", "{folder}/none.hdf5"], "no dataset file at"),
    (["--env", "ant-medium-v2"], "cannot tell the task of 'ant-medium-v2'"),
    (["--eval-env", "Ant-v4"], "--eval-env Ant-v4 is not one of"),
    (["--eval-env", "Walker2d-v4"], "has (obs, act) sizes (17, 6)"),
    (["--track", "--wandb-project-name", ""], "wandb"),
    (["--seed", "one"], TYRO),
]
SAMPLER = [  # the DWM's sampling flags (train_dwm.py --prediction-error, the RL scripts, benchmarks/prediction_error.py)
    (["--guidance=-1"], "--guidance must be in [0, inf)"),
    (["--guidance", "nan"], "--guidance must be in [0, inf), got nan"),
    (["--sampling-steps", "0"], "--sampling-steps must be in [1, inf)"),
    (["--temperature=-0.5"], "--temperature must be in [0, inf)"),
    (["--prediction-windows", "0"], "--prediction-windows must be in [1, inf)"),
]
SAMPLER_RL = SAMPLER[:-1]  # the RL scripts sample futures but measure no prediction error
LEARNER = [  # the offline RL loop of every RL script
    (["--horizon", "0"], "--horizon must be in [1, inf), got 0"),
    (["--num-iterations", "0"], "--num-iterations must be in [1, inf)"),
    (["--batch-size", "0"], "--batch-size must be in [1, inf)"),
    (["--gamma", "1"], "--gamma must be in [0, 1), got 1.0"),
    (["--learning-rate", "0"], "--learning-rate must be in (0, inf)"),
    (["--tau", "0"], "--tau must be in (0, 1]"),
    (["--tau", "1.5"], "--tau must be in (0, 1]"),
    (["--target-bound", "tight"], TYRO),
    (["--eval-every", "0"], "--eval-every must be in [1, inf)"),
    (["--eval-episodes", "0"], "--eval-episodes must be in [1, inf)"),
    (["--log-every", "0"], "--log-every must be in [1, inf)"),
]
DWM_MVE = [  # Diffusion-MVE's flags of the DWM scripts
    (["--world-model", "gan"], TYRO),
    (["--checkpoint", "{folder}/none.pt"], "no DWM checkpoint at"),
    (["--checkpoint", "{file}"], "is not a DWM checkpoint"),
    (
        ["--checkpoint", "{checkpoint}", "--horizon", "8"],
        "--horizon 8 must be in [1, T) with T = 8",
    ),
    (["--rtg", "nan"], "--rtg must be in (-inf, inf), got nan"),
    (["--rtg", "inf"], "--rtg must be in (-inf, inf), got inf"),
    (
        ["--checkpoint", "{checkpoint}", "--sampling-steps", "6"],
        "--sampling-steps must be at most the checkpoint's K",
    ),
    (["--futures-per-pair=-1"], "--futures-per-pair must be in [0, inf)"),
    (
        ["--checkpoint", "{checkpoint}", "--futures-per-pair", "1000000000"],
        "the rollout cache of --futures-per-pair",
    ),
    (["--cache-batch-size", "0"], "--cache-batch-size must be in [1, inf)"),
    (["--world-model", "none", "--batch-size", "0"], "--batch-size must be in [1, inf)"),
]
TD3BC = [
    (["--policy-noise=-0.2"], "--policy-noise must be in [0, inf)"),
    (["--noise-clip=-0.5"], "--noise-clip must be in [0, inf)"),
    (["--policy-frequency", "0"], "--policy-frequency must be in [1, inf)"),
    (["--alpha=-2.5"], "--alpha must be in [0, inf)"),
]
AWR = [(["--beta=-3"], "--beta must be in [0, inf)"), (["--beta", "inf"], "--beta must be in [0, inf), got inf"),
       (["--max-weight", "0"], "--max-weight must be in (0, inf)")]  # fmt: skip
EXPECTILE = [(["--expectile", "2"], "--expectile must be in (0, 1), got 2.0"),
             (["--expectile", "1"], "--expectile must be in (0, 1)"), (["--expectile", "0"], "must be in (0, 1)")]  # fmt: skip
KAPPA = [(["--kappa=-1"], "--kappa must be in [0, inf), got -1.0")]
OWN = {
    "train_dwm.py": SAMPLER
    + [
        (["--checkpoint", "{folder}"], "is a folder"),
        (["--resume"], "--resume but no training state at"),
        (["--checkpoint-every", "0"], "--checkpoint-every must be in [1, inf)"),
        (["--holdout-fraction", "1"], "--holdout-fraction must be in [0, 1)"),
        (["--holdout-fraction=-0.1"], "--holdout-fraction must be in [0, 1)"),
        (["--sequence-length", "1"], "--sequence-length must be in [2, inf)"),
        (
            ["--sequence-length", "6"],
            "--sequence-length must be a multiple of 4 for the paper U-Net",
        ),
        (
            ["--preset", "small", "--sequence-length", "10"],
            "--sequence-length must be a multiple of 4",
        ),
        (
            ["--dataset-path", "{timeouts_only}", "--sequence-length", "64"],
            "has no window of 64 steps to train on",
        ),
        (["--holdout-fraction", "0.999"], "has no window of 8 steps to train on"),
        (["--diffusion-steps", "0"], "--diffusion-steps must be in [1, inf)"),
        (["--preset", "huge"], TYRO),
        (["--prediction", "noise"], TYRO),
        (["--state-normalizer", "minmax"], TYRO),
        (["--p-uncond", "1.5"], "--p-uncond must be in [0, 1]"),
        (["--gamma", "1.01"], "--gamma must be in [0, 1]"),
        (["--batch-size", "0"], "--batch-size must be in [1, inf)"),
        (["--learning-rate=-1e-4"], "--learning-rate must be in (0, inf)"),
        (["--num-iterations", "0"], "--num-iterations must be in [1, inf)"),
        (["--ema-every", "0"], "--ema-every must be in [1, inf)"),
        (["--ema-decay", "1.1"], "--ema-decay must be in [0, 1]"),
        (["--ema-start=-1"], "--ema-start must be in [0, inf)"),
        (["--prediction-error"], "no DWM checkpoint at"),
        (
            ["--prediction-error", "--checkpoint", "{checkpoint}", "--sampling-steps", "6"],
            "at most the checkpoint's K",
        ),
        (["--log-every", "0"], "--log-every must be in [1, inf)"),
    ],
    "dwm_td3bc.py": SAMPLER_RL + LEARNER + DWM_MVE + TD3BC,
    "dwm_iql.py": SAMPLER_RL
    + LEARNER
    + DWM_MVE
    + AWR
    + EXPECTILE
    + [(["--lam", "1.5"], "--lam must be in [0, 1]")],
    "dwm_pql.py": SAMPLER_RL
    + LEARNER
    + DWM_MVE
    + AWR
    + KAPPA
    + [(["--num-samples", "1"], "must be in [2, inf)")],
    "onestep_mve.py": LEARNER
    + TD3BC
    + AWR
    + EXPECTILE
    + KAPPA
    + [
        (["--holdout-fraction", "1"], "--holdout-fraction must be in [0, 1)"),
        (["--model-checkpoint", "{folder}"], "is a folder"),
        (["--model-checkpoint", "{file}"], "is not a one-step model checkpoint"),
        (["--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
        (["--model-batch-size", "0"], "--model-batch-size must be in [1, inf)"),
        (["--model-learning-rate", "0"], "--model-learning-rate must be in (0, inf)"),
        (["--algo", "sac"], TYRO),
        (["--model-only", "--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
    ],
    "transformer_mve.py": LEARNER
    + TD3BC
    + AWR
    + EXPECTILE
    + KAPPA
    + [
        (["--holdout-fraction", "1"], "--holdout-fraction must be in [0, 1)"),
        (["--holdout-fraction", "0.999"], "has no window of 8 steps to train on"),
        (["--model-checkpoint", "{folder}"], "is a folder"),
        (["--model-checkpoint", "{file}"], "is not a Transformer checkpoint"),
        (
            ["--model-checkpoint", "{checkpoint}"],
            "is another model's checkpoint, not a Transformer",
        ),
        (
            ["--model-checkpoint", "{transformer}", "--horizon", "8"],
            "--horizon 8 must be in [1, T) with the",
        ),
        (
            ["--sequence-length", "4", "--horizon", "4"],
            "--horizon 4 must be in [1, T) with the Transformer's T = 4",
        ),
        (["--sequence-length", "1"], "--sequence-length must be in [2, inf)"),
        (["--preset", "huge"], TYRO),
        (["--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
        (["--model-batch-size", "0"], "--model-batch-size must be in [1, inf)"),
        (["--model-learning-rate", "0"], "--model-learning-rate must be in (0, inf)"),
        (["--weight-decay=-1"], "--weight-decay must be in [0, inf)"),
        (["--warmup-steps", "0"], "--warmup-steps must be in [1, inf)"),
        (["--dropout", "1"], "--dropout must be in [0, 1)"),
        (["--grad-clip", "0"], "--grad-clip must be in (0, inf)"),
        (["--model-only", "--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
        (["--algo", "sac"], TYRO),
        (["--rtg", "nan"], "--rtg must be in (-inf, inf), got nan"),
        (["--futures-per-pair=-1"], "--futures-per-pair must be in [0, inf)"),
        (
            ["--model-checkpoint", "{transformer}", "--futures-per-pair", "1000000000"],
            "the rollout cache of",
        ),
        (["--cache-batch-size", "0"], "--cache-batch-size must be in [1, inf)"),
        (["--lam", "1.5"], "--lam must be in [0, 1]"),
        (["--num-samples", "1"], "--num-samples must be in [2, inf)"),
    ],
    "decision_diffuser.py": SAMPLER_RL
    + [
        (["--sequence-length", "1"], "--sequence-length must be in [2, inf)"),
        (
            ["--sequence-length", "30"],
            "--sequence-length must be a multiple of 4 for the paper U-Net",
        ),
        (
            ["--dataset-path", "{timeouts_only}", "--sequence-length", "64"],
            "has no window of 64 steps to train on",
        ),
        (["--diffusion-steps", "0"], "--diffusion-steps must be in [1, inf)"),
        (["--diffusion-steps", "2"], "--sampling-steps 3 must be at most --diffusion-steps"),
        (["--preset", "huge"], TYRO),
        (["--p-uncond", "1.5"], "--p-uncond must be in [0, 1]"),
        (["--gamma", "1.01"], "--gamma must be in [0, 1]"),
        (["--batch-size", "0"], "--batch-size must be in [1, inf)"),
        (["--learning-rate=-1e-4"], "--learning-rate must be in (0, inf)"),
        (["--num-iterations", "0"], "--num-iterations must be in [1, inf)"),
        (["--ema-every", "0"], "--ema-every must be in [1, inf)"),
        (["--ema-decay", "1.1"], "--ema-decay must be in [0, 1]"),
        (["--ema-start=-1"], "--ema-start must be in [0, inf)"),
        (["--rtg", "nan"], "--rtg must be in (-inf, inf), got nan"),
        (["--eval-every", "0"], "--eval-every must be in [1, inf)"),
        (["--eval-episodes", "0"], "--eval-episodes must be in [1, inf)"),
        (["--log-every", "0"], "--log-every must be in [1, inf)"),
    ],
    "dwm_iql_relabel.py": SAMPLER_RL  # DWM-IQL's cases, less the model-free twin and the cache
    + LEARNER
    + [
        case
        for case in DWM_MVE
        if not {"--world-model", "--futures-per-pair", "--cache-batch-size"}
        & {flag.split("=")[0] for flag in case[0]}
    ]
    + AWR
    + EXPECTILE
    + [
        (["--warmup-fraction", "1.5"], "--warmup-fraction must be in [0, 1]"),
        (["--finetune-batch-size", "0"], "--finetune-batch-size must be in [1, inf)"),
        (["--finetune-learning-rate", "0"], "--finetune-learning-rate must be in (0, inf)"),
        (["--p-uncond=-0.1"], "--p-uncond must be in [0, 1]"),
    ],
    "data_augmentation.py": LEARNER[1:]  # no --horizon: its learners take one-step targets
    + TD3BC
    + AWR
    + EXPECTILE
    + [
        (["--model-checkpoint", "{folder}"], "is a folder"),
        (["--model-checkpoint", "{file}"], "is not a transition model of data_augmentation.py"),
        (["--model-checkpoint", "{checkpoint}"], "is not a transition model"),  # a DWM's
        (["--preset", "huge"], TYRO),
        (["--diffusion-steps", "0"], "--diffusion-steps must be in [1, inf)"),
        (["--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
        (["--model-batch-size", "0"], "--model-batch-size must be in [1, inf)"),
        (["--model-learning-rate", "0"], "--model-learning-rate must be in (0, inf)"),
        (["--model-only", "--model-iterations", "0"], "--model-iterations must be in [1, inf)"),
        (["--synthetic-size=-1"], "--synthetic-size must be in [0, inf), got -1"),
        (["--sampling-steps", "0"], "--sampling-steps must be in [1, inf)"),
        (["--sampling-steps", "6"], "--sampling-steps 6 must be at most --diffusion-steps"),
        (["--temperature=-0.5"], "--temperature must be in [0, inf)"),
        (["--sample-batch-size", "0"], "--sample-batch-size must be in [1, inf)"),
        (["--algo", "sac"], TYRO),
    ],
}
# --resume with no run of the command in --output-dir (the scripts with a model of their own have
# none there either, and say so before they train one)
RESUME = {"dwm_td3bc.py": ["--world-model", "none"], "dwm_iql.py": ["--world-model", "none"],
          "dwm_pql.py": ["--world-model", "none"], "dwm_iql_relabel.py": ["--checkpoint", "{checkpoint}"],
          "decision_diffuser.py": ["--preset", "small"], "onestep_mve.py": [], "transformer_mve.py": [],
          "data_augmentation.py": []}  # fmt: skip
for script, flags in RESUME.items():
    modelled = script in ("onestep_mve.py", "transformer_mve.py", "data_augmentation.py")
    OWN[script].append(
        ([*flags, "--resume"], "--resume but no run " + "here: no model at" * modelled)
    )
CASES = [(script, flags, message) for script in SCRIPTS for flags, message in COMMON + OWN[script]]


def bad_files(folder, good):
    """(name, path, message): D4RL-format files that are wrong in one way each, made from a real rollout file."""
    with h5py.File(good) as file:
        columns = {key: file[key][()] for key in KEYS}
    n = len(columns["rewards"])

    def write(name, changes, drop=()):
        path = folder / f"{name}.hdf5"
        with h5py.File(path, "w") as file:
            for key, values in (columns | changes).items():
                if key not in drop:
                    file.create_dataset(key, data=values)
        return path

    # without next_observations a file is D4RL's maze2d or antmaze form: the next rows stand in,
    # unless every row is a timeout's
    cases = [
        ("no-next", write("no-next", {"timeouts": np.ones(n)}, drop=["next_observations"]),
         "holds no transition with a next observation"),
    ]  # fmt: skip
    for key in KEYS:
        if key != "next_observations":
            cases.append((f"no-{key}", write(f"no-{key}", {}, drop=[key]), f"has no array {key!r}"))
        cases += [
            (
                f"text-{key}",
                write(f"text-{key}", {key: np.array([b"x"] * n)}),
                f"{key} holds |S1 data, not numbers",
            ),
            (
                f"short-{key}",
                write(f"short-{key}", {key: columns[key][:-1]}),
                f"{key} has {n - 1} rows"
                if key != "observations"
                else f"actions has {n} rows but observations has {n - 1}",
            ),
            (f"scalar-{key}", write(f"scalar-{key}", {key: np.float32(1)}), f"{key} has shape ()"),
        ]
    for key in ("observations", "actions", "next_observations"):
        bad = columns[key].copy()
        bad[7, 0] = np.nan
        cases += [
            (f"nan-{key}", write(f"nan-{key}", {key: bad}), f"{key} holds NaN or inf"),
            (
                f"flat-{key}",
                write(f"flat-{key}", {key: columns[key][:, 0]}),
                f"{key} has shape ({n},)",
            ),
        ]
    cases += [
        ("inf-rewards", write("inf-rewards", {"rewards": np.where(np.arange(n) == 3, np.inf, columns["rewards"])}),
         "rewards holds NaN or inf"),
        ("wide-rewards", write("wide-rewards", {"rewards": np.stack([columns["rewards"]] * 2, 1)}),
         f"rewards has shape ({n}, 2)"),
        ("count-terminals", write("count-terminals", {"terminals": columns["terminals"].astype(np.int64) * 2}),
         "terminals holds values other than 0 and 1"),
        ("nan-timeouts", write("nan-timeouts", {"timeouts": np.full(n, np.nan)}), "timeouts holds NaN or inf"),
        ("half-timeouts", write("half-timeouts", {"timeouts": np.full(n, 0.5)}), "timeouts holds values other than"),
        ("narrow-next", write("narrow-next", {"next_observations": columns["next_observations"][:, :5]}),
         "next_observations and observations have different shapes"),
        ("empty", write("empty", {key: values[:0] for key, values in columns.items()}), "holds no transitions"),
        ("group", write("group", {}, drop=["rewards"]), "has no array 'rewards'"),
    ]  # fmt: skip
    with h5py.File(folder / "group.hdf5", "a") as file:
        file.create_group("rewards")
    (folder / "text.hdf5").write_text("observations,actions\n1,2\n")
    cases.append(("not-hdf5", folder / "text.hdf5", "as HDF5"))
    return cases


@pytest.fixture(scope="module")
def places(tmp_path_factory, hopper_file, dwm_checkpoint, transformer_checkpoint):
    """The files the cases point at: a plain file, an empty folder, a DWM, a data file of timeouts alone, a
    Transformer world model."""
    folder = tmp_path_factory.mktemp("bad_input")
    (folder / "file.txt").write_text("not a folder\n")
    (folder / "empty").mkdir()
    timeouts_only = (
        folder / "timeouts-only.hdf5"
    )  # every episode cut by a timeout, none longer than 60 steps
    with h5py.File(hopper_file) as source, h5py.File(timeouts_only, "w") as file:
        for key in KEYS:
            file.create_dataset(key, data=source[key][()])
        file["timeouts"][...] = source["terminals"][()] | source["timeouts"][()]
        file["terminals"][...] = False
    return {
        "file": folder / "file.txt", "folder": folder / "empty", "checkpoint": dwm_checkpoint,
        "timeouts_only": timeouts_only, "data": hopper_file, "transformer": transformer_checkpoint,
    }  # fmt: skip


def run_in_process(script, argv, capsys):
    """Run `script` as __main__ with `argv`; return (exit code, what it printed)."""
    old_argv, sys.argv = sys.argv, [str(ROOT / script), *argv]
    try:
        runpy.run_path(str(ROOT / script), run_name="__main__")
        code = 0
    except SystemExit as stop:
        code = stop.code
    finally:
        sys.argv = old_argv
    printed = capsys.readouterr()
    return code, printed.out + printed.err


def files_under(folder):
    return sorted(path.relative_to(folder) for path in folder.rglob("*"))


def expect_refusal(script, flags, message, places, tmp_path, capsys):
    output, d4rl = tmp_path / "out", tmp_path / "d4rl"
    names = places | {"d4rl": d4rl}
    flags = [flag.format(**names) for flag in flags]
    defaults = [
        "--dataset-path",
        str(places["data"]),
        "--output-dir",
        str(output),
        "--data-dir",
        str(d4rl),
    ]
    before = files_under(tmp_path)
    code, printed = run_in_process(script, defaults + flags, capsys)
    assert files_under(tmp_path) == before, f"{script} {flags} wrote files"
    assert "Traceback" not in printed
    if message == TYRO:
        assert code == 2 and flags[0] in printed, printed
    else:
        assert isinstance(code, str) and "\n" not in code and code.startswith("error: "), (
            code,
            printed,
        )
        assert message in code, code


@pytest.mark.parametrize(
    ("script", "flags", "message"), CASES, ids=[f"{s}:{' '.join(f)}" for s, f, _ in CASES]
)
def test_a_bad_argument_is_refused_before_any_work(
    script, flags, message, places, tmp_path, capsys
):
    if flags[0] == "--track" and message == "wandb":
        try:
            import wandb  # noqa: F401

            message = "--track needs a non-empty --wandb-project-name"
        except ImportError:
            message = "which is not installed; pip install wandb"
    expect_refusal(script, flags, message, places, tmp_path, capsys)


def test_every_argument_of_every_script_has_a_case():
    for script in SCRIPTS:
        fields = {
            field.name for field in dataclasses.fields(runpy.run_path(str(ROOT / script))["Args"])
        }
        flagged = {
            flag[2:].split("=")[0].replace("-", "_")
            for s, flags, _ in CASES
            if s == script
            for flag in flags
        }
        missing = fields - flagged
        assert not missing, f"{script}: no bad-input case for {sorted(missing)}"


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_bad_dataset_file_is_refused_before_any_work(
    script, places, tmp_path_factory, tmp_path, capsys
):
    folder = tmp_path_factory.mktemp(f"bad_files_{script[:-3]}")
    for name, path, message in bad_files(folder, places["data"]):
        expect_refusal(script, ["--dataset-path", str(path)], message, places, tmp_path, capsys)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_real_cli_prints_one_line_and_exits_non_zero(script, places, tmp_path):
    result = run_script(
        script, "--dataset-path", places["data"], "--output-dir", tmp_path / "out", "--batch-size", "0"
    )  # fmt: skip
    assert result.returncode == 1
    assert result.stderr == "error: --batch-size must be in [1, inf), got 0\n"
    assert not (tmp_path / "out").exists()


def test_the_cache_refusal_names_the_memory(places, tmp_path, capsys):
    argv = ["--dataset-path", str(places["data"]), "--output-dir", str(tmp_path / "out")]
    argv += ["--checkpoint", str(places["checkpoint"]), "--futures-per-pair", "1000000000"]
    code, _ = run_in_process("dwm_iql.py", argv, capsys)
    needed, free = map(
        float, re.search(r"needs ([\d.]+) GiB and cpu has ([\d.]+) GiB free", code).groups()
    )
    assert needed > free > 0
