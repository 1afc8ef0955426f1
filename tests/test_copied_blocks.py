"""The blocks copied between the scripts (CleanRL's one-file style) must stay identical."""

import re

import pytest
from conftest import ROOT

# the blocks each script carries, in this order
SCRIPTS = {
    "train_dwm.py": ["d4rl-data", "dwm-network", "dwm-sampler", "run-utilities", "dwm-windows"],
    "dwm_td3bc.py": [
        "d4rl-data",
        "dwm-network",
        "dwm-sampler",
        "run-utilities",
        "target-watch",
        "rollout-cache",
        "evaluation",
    ],
    "dwm_iql.py": [
        "d4rl-data",
        "dwm-network",
        "dwm-sampler",
        "run-utilities",
        "target-watch",
        "rollout-cache",
        "evaluation",
    ],
    "dwm_pql.py": [
        "d4rl-data",
        "dwm-network",
        "dwm-sampler",
        "run-utilities",
        "target-watch",
        "rollout-cache",
        "evaluation",
    ],
    "onestep_mve.py": [
        "d4rl-data",
        "dwm-network",
        "dwm-sampler",
        "run-utilities",
        "dwm-windows",
        "target-watch",
        "evaluation",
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
        assert text == copied_blocks(source)[name], f"{script}: copied block {name} differs from {source}"
