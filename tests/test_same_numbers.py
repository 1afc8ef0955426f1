"""benchmarks/same_numbers.py: what counts as a moved number, and its one-line error."""

import sys

from conftest import ROOT, run_script

sys.path.insert(0, str(ROOT / "benchmarks"))
import same_numbers


def test_every_moved_leaf_is_listed_and_nothing_else():
    recorded = {
        "losses": [0.5, 0.25],
        "run": {"evaluations": [{"return_mean": 10.0}], "mean_raw_target": 3.0},
    }
    assert same_numbers.differences(recorded, recorded) == []
    measured = {
        "losses": [0.5, 0.25000001],
        "run": {"evaluations": [{"return_mean": 10.0}], "extra": 1},
    }
    assert same_numbers.differences(recorded, measured) == [
        "/losses[1]: recorded 0.25, now 0.25000001",
        "/run/mean_raw_target: recorded 3.0, now None",
        "/run/extra: recorded None, now 1",
    ]
    assert same_numbers.differences({"evaluations": [1.0]}, {"evaluations": [1.0, 2.0]}) == [
        "/evaluations: recorded [1.0], now [1.0, 2.0]"
    ]


def test_it_needs_exactly_one_of_record_and_check():
    result = run_script("benchmarks/same_numbers.py")
    assert (
        result.returncode == 1
        and result.stderr.strip() == "error: pass exactly one of --record FILE and --check FILE"
    )
