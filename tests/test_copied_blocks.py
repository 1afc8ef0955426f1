"""The blocks copied between the scripts (CleanRL's one-file style) must stay identical, and every
script reads in the order it runs: the algorithm and its loop first, the copied infrastructure after."""

import ast
import re

import pytest
from conftest import ROOT

# the blocks each script carries, in this order
DATA_MODEL_SAMPLER = ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities"]
RL = DATA_MODEL_SAMPLER + ["target-watch", "rollout-cache", "evaluation", "resume"]
SCRIPTS = {
    "train_dwm.py": ["dwm-loss", *DATA_MODEL_SAMPLER, "dwm-windows"],
    "dwm_td3bc.py": RL,
    "dwm_iql.py": RL,
    "dwm_pql.py": RL,
    "onestep_mve.py": [
        "d4rl-data",
        "run-utilities",
        "dwm-windows",
        "target-watch",
        "evaluation",
        "resume",
    ],
    "transformer_mve.py": [
        "d4rl-data",
        "run-utilities",
        "dwm-windows",
        "target-watch",
        "rollout-cache",
        "evaluation",
        "resume",
    ],
    "decision_diffuser.py": DATA_MODEL_SAMPLER + ["dwm-windows", "evaluation", "resume"],
    "data_augmentation.py": ["d4rl-data", "run-utilities", "target-watch", "evaluation", "resume"],
    "dwm_iql_relabel.py": [
        "dwm-loss",
        *DATA_MODEL_SAMPLER,
        "dwm-windows",
        "target-watch",
        "evaluation",
        "resume",
    ],
}


def copied_blocks(script: str) -> dict[str, str]:
    text = (ROOT / script).read_text()
    pattern = r"# --- copied block: ([\w-]+) \(keep identical in every script\) ---\n(.*?)# --- end copied block ---"
    return dict(re.findall(pattern, text, re.DOTALL))


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_every_copy_of_a_block_is_identical(script):
    blocks = copied_blocks(script)
    assert list(blocks) == SCRIPTS[script]
    for name, text in blocks.items():
        source = "train_dwm.py" if name in SCRIPTS["train_dwm.py"] else "dwm_td3bc.py"
        assert text == copied_blocks(source)[name], (
            f"{script}: copied block {name} differs from {source}"
        )


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_every_script_reads_in_the_order_it_runs(script):
    """The docstring, imports, `Args`, the algorithm (`# ALGO LOGIC`), `main` with the setup and the
    loop, then the copied blocks (train_dwm.py's own DWM loss, its algorithm, before `main`), and
    the CLI entry last, which only calls `main`."""
    text = (ROOT / script).read_text()
    tree = ast.parse(text)
    line_of = {node.name: node.lineno for node in tree.body if hasattr(node, "name")}
    lines = text.splitlines()
    algorithm = next(i for i, line in enumerate(lines, 1) if line.startswith("# ALGO LOGIC"))
    blocks = [(i, line.split()[4]) for i, line in enumerate(lines, 1)
              if line.startswith("# --- copied block: ")]  # fmt: skip
    infrastructure = [i for i, name in blocks if (script, name) != ("train_dwm.py", "dwm-loss")]
    assert line_of["Args"] < algorithm < line_of["main"] < min(infrastructure)
    entry = tree.body[-1]
    assert ast.unparse(entry) == "if __name__ == '__main__':\n    main(tyro.cli(Args))"


# The abbreviations a learner meets, each spelled out in every script that uses it (issue 55).
ABBREVIATIONS = {
    "DWM": "Diffusion World Model", "RTG": "return-to-go", "MVE": "model-based value expansion",
    "TD": "temporal-difference", "EMA": "exponential moving average", "RL": "reinforcement learning",
    "AWR": "advantage-weighted regression", "IQL": "implicit Q-learning", "BC": "behavior cloning",
    "TD3": "twin delayed", "PQL": "pessimistic Q-learning", "SAC": "soft actor-critic",
    "CDF": "cumulative distribution function", "MLP": "multilayer perceptron",
    "NLL": "negative log-likelihood", "DD": "Decision Diffuser", "DA": "data augmentation",
}  # fmt: skip


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_every_abbreviation_a_script_uses_is_spelled_out_in_it(script):
    """`full (ABBR)` or `ABBR (full ...`, once, wherever the script first needs it; "Diff-MVE" is
    not a second name for Diffusion-MVE."""
    text = (ROOT / script).read_text()
    assert "Diff-MVE" not in text
    unexplained = [short for short, full in ABBREVIATIONS.items()
                   if re.search(rf"(?<![\w-]){re.escape(short)}(?!\w)", text)
                   and not re.search(rf"{full}[^()]{{0,40}}\({re.escape(short)}\b|"
                                     rf"\b{re.escape(short)} \({full}", text, re.IGNORECASE)]  # fmt: skip
    assert not unexplained, f"{script} never spells out {', '.join(unexplained)}"
