"""benchmarks/train_speed.py's same-run comparisons (``--against``): the ratios it records, the table rendered from
them, and its check of the checkout it is given (the measurements themselves are a benchmark, not a test)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import load_script

from omiga.bench import speed_tables

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def train_speed():
    return load_script(REPO / "benchmarks" / "train_speed.py", "train_speed")


def test_ratios_are_ours_over_theirs_best_and_round_by_round(train_speed) -> None:
    ours, theirs = [10.0, 12.0, 6.0], [5.0, 8.0, 4.0]   # rounds' ratios 2, 1.5, 1.5
    assert train_speed.ratios(ours, theirs) == {"best": 1.5, "median_of_rounds": 1.5}
    summary = train_speed.against_summary(ours, theirs, [1.0, 1.0, 3.0], [2.0, 2.0, 2.0])
    assert summary["iterations_per_s"] == {"best": 8.0, "median": 5.0, "rounds": [5.0, 8.0, 4.0]}
    assert summary["iterations_per_cpu_s"]["best"] == 2.0
    assert summary["cpu_ratio"] == {"best": 1.5, "median_of_rounds": 0.5}


def test_against_table_gives_both_checkouts_speed_and_flops() -> None:
    def algorithm(speed: float, flops: float, against_speed: float, against_flops: float) -> dict:
        return {"iterations_per_s": {"best": speed}, "xla_flops_per_update": flops * 1e9,
                "against": {"iterations_per_s": {"best": against_speed}, "xla_flops_per_update": against_flops * 1e9,
                            "ratio": {"best": speed / against_speed, "median_of_rounds": 1.1}}}

    record = {"git": {"commit": "a" * 40}, "machine": {"env": {"XLA_FLAGS": None}},
              "against": {"code": "before", "git": {"commit": "b" * 40}, "xla_flags": "--xla_flag=dot"},
              "shapes": {"ant": {"algorithms": {"omiga": algorithm(80.0, 0.52, 80.0, 0.52),
                                                "omar": algorithm(5.0, 8.47, 4.0, 10.84)}}}}
    table = speed_tables.against_table(record)
    assert table.startswith("This run's code (commit aaaaaaaaaa, XLA_FLAGS none) against before "
                            "(commit bbbbbbbbbb, XLA_FLAGS `--xla_flag=dot`)")
    assert "| omar | 5.0 / 4.0 (1.25x; 1.10x) | 8.47 / 10.84 |" in table.splitlines()


def test_against_needs_a_checkout_of_omiga(train_speed, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        train_speed.main(["--against", str(tmp_path), "--no-torch"])
    assert exit_info.value.code == 2
    assert f"--against {tmp_path}: not a checkout of omiga (no omiga/__init__.py there)" in capsys.readouterr().err
