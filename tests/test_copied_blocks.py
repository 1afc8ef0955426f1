"""The blocks copied between the scripts (CleanRL's one-file style) must stay identical."""

import re

import pytest
from conftest import ROOT

# the blocks each script carries, in this order
SCRIPTS = {
    "train_dwm.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities", "dwm-windows"],
    "dwm_td3bc.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities"],
    "dwm_iql.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities"],
    "dwm_pql.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities"],
    "onestep_mve.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities", "dwm-windows"],
}


def copied_blocks(script: str) -> dict[str, str]:
    text = (ROOT / script).read_text()
    pattern = r"# --- copied block: ([\w-]+) \(keep identical in every script\) ---\n(.*?)# --- end copied block ---"
    return dict(re.findall(pattern, text, re.DOTALL))


@pytest.mark.parametrize("script", list(SCRIPTS)[1:])
def test_blocks_are_identical_to_train_dwm(script):
    reference, blocks = copied_blocks("train_dwm.py"), copied_blocks(script)
    assert list(blocks) == SCRIPTS[script]
    for name in SCRIPTS[script]:
        assert blocks[name] == reference[name], f"{script}: copied block {name} differs from train_dwm.py"


def test_train_dwm_holds_every_block():
    assert list(copied_blocks("train_dwm.py")) == SCRIPTS["train_dwm.py"]
