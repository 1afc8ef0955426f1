"""The blocks copied between the scripts (CleanRL's one-file style) must stay identical."""

import re

import pytest
from conftest import ROOT

SCRIPTS = ["train_dwm.py", "dwm_td3bc.py", "dwm_iql.py", "dwm_pql.py"]
BLOCKS = ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities"]


def copied_blocks(script: str) -> dict[str, str]:
    text = (ROOT / script).read_text()
    pattern = r"# --- copied block: ([\w-]+) \(keep identical in every script\) ---\n(.*?)# --- end copied block ---"
    return dict(re.findall(pattern, text, re.DOTALL))


@pytest.mark.parametrize("script", SCRIPTS[1:])
def test_blocks_are_identical_to_train_dwm(script):
    reference, blocks = copied_blocks("train_dwm.py"), copied_blocks(script)
    assert list(reference) == BLOCKS and list(blocks) == BLOCKS  # all of them, in the same order
    for name in BLOCKS:
        assert blocks[name] == reference[name], f"{script}: copied block {name} differs from train_dwm.py"
