"""``omiga report``: the report's numbers are the fixture records' statistics, the published table matches by task
and quality, figures are PNGs, marl_eval.json holds the records' values, the precision verdict follows the data,
and bad inputs stop with one line naming them."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import load_script

from omiga.bench import aggregates, cells, report, speed_tables, statistics, tables
from omiga.bench.records import load_records, record_path, write_record
from omiga.bench.suites import trained_config
from omiga.cli import report as report_cli
from omiga.cli.options import OneLineParser
from omiga.datasets.registry import load_registry
from omiga.errors import OmigaInputError

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
SEEDS = (0, 1, 2)
# dataset: (task, quality, base return)
MUJOCO = {"hopper-3x1-expert-lite": ("hopper-3x1", "expert", 900.0), "hopper-3x1-medium-lite": ("hopper-3x1", "medium", 600.0),
          "ant-2x4-expert-lite": ("ant-2x4", "expert", 2000.0), "ant-2x4-medium-lite": ("ant-2x4", "medium", 1400.0)}
SMAX = {"smax-6h_vs_8z-good-lite": ("smax-6h_vs_8z", "good", 15.0), "smax-6h_vs_8z-poor-lite": ("smax-6h_vs_8z", "poor", 8.0)}
OFFSET = {"bc": 0.0, "icq": 50.0, "omiga": 120.0, "omiga-w/o-w": 60.0, "omiga-local-w": 90.0, "omar": 30.0}


def final_return(dataset: str, algo: str, seed: int, shift: float = 0.0) -> float:
    base = {**MUJOCO, **SMAX}[dataset][2]
    return base + OFFSET[algo] + 7.0 * seed ** 2 + shift


def make_record(suite: str, dataset: str, algo: str, seed: int, overrides: dict[str, Any] | None = None,
                shift: float = 0.0, seeds: tuple[int, ...] = SEEDS) -> dict[str, Any]:
    """A run record as the sweep runner writes it: two evaluations, the second the final one, trained with the
    config the cell trains with now (its matmul dtype unstated)."""
    overrides = overrides or {}
    config = {k: v for k, v in json.loads(json.dumps(trained_config(algo, dataset, overrides))).items() if k != "compute_dtype"}
    task, quality, base = {**MUJOCO, **SMAX}[dataset]
    smax = dataset.startswith("smax-")
    final = final_return(dataset, algo, seed, shift)

    def evaluation(step: int, value: float) -> dict[str, Any]:
        return {"step": step, "return_mean": value, "return_std": 5.0,
                "normalised_score": None if smax else value / 10, "win_rate": min(1.0, value / 40) if smax else None}

    label = " ".join([algo, *(f"{k}={v}" for k, v in overrides.items())])
    slug = algo.replace("/", "") + "".join(f"+{k}={v}" for k, v in overrides.items())
    evaluations = [evaluation(2500, final / 2), evaluation(5000, final)]
    return {"suite": suite, "protocol": "reduced", "cell": f"{dataset}/{slug}", "label": label, "algo": algo,
            "overrides": overrides, "algo_config": config, "train_config": {"steps": 5000, "eval_episodes": 32, "seeds": list(seeds)},
            "dataset": dataset, "task": task, "quality": quality, "env": "smax" if smax else "mamujoco",
            "dataset_checksum": load_registry()["datasets"][dataset]["checksum"], "behaviour_return": {"mean": base * 0.8, "std": 10.0},
            "behaviour_win_rate": 0.25 if smax else None, "seed": seed, "seeds_in_batch": list(seeds),
            "evaluations": evaluations, "final": evaluations[-1], "iterations_per_s": 100.0, "train_seconds": 50.0,
            "wall_seconds": 60.0, "commit": "abc1234", "device": "cpu (test)", "finished": "2026-01-01T00:00:00+00:00"}


def fixture_records() -> list[dict[str, Any]]:
    """2 tasks x 2 qualities x 3 labels x 3 seeds (one cell missing, one with 2 seeds), an alpha sweep, the
    ablation of w, a float32 / bfloat16 pair and SMAX cells with win rates and a per-dataset alpha."""
    records = []
    for dataset in MUJOCO:
        for algo in ("bc", "icq", "omiga"):
            if (dataset, algo) == ("ant-2x4-expert-lite", "icq"):
                continue  # a missing cell
            seeds = SEEDS[:2] if (dataset, algo) == ("hopper-3x1-expert-lite", "bc") else SEEDS
            records += [make_record("table1-mujoco", dataset, algo, s) for s in seeds]
    for alpha, shift in ((0.5, -100.0), (2.0, 0.0), (10.0, -50.0)):
        records += [make_record("alpha", "hopper-3x1-medium-lite", "omiga", s, {"alpha": alpha}, shift) for s in SEEDS]
    for algo in ("omiga", "omiga-w/o-w", "omiga-local-w"):
        records += [make_record("ablation-w", "ant-2x4-medium-lite", algo, s) for s in SEEDS]
    for dtype, shift in (("float32", 0.0), ("bfloat16", 3.0)):
        records += [make_record("precision", "hopper-3x1-medium-lite", "omiga", s, {"compute_dtype": dtype}, shift)
                    for s in SEEDS]
    for dataset in SMAX:
        for algo in ("bc", "omiga"):
            overrides = {"alpha": 2.0} if (dataset, algo) == ("smax-6h_vs_8z-poor-lite", "omiga") else {}
            records += [make_record("table1-smac", dataset, algo, s, overrides) for s in SEEDS]
    return records


def write_records(root: Path, records: list[dict[str, Any]]) -> Path:
    for r in records:
        write_record(record_path(root, r["suite"], r["protocol"], r["cell"], r["seed"]), r)
    return root


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The fixture records written as a sweep would, read back, and the report written from them."""
    root = tmp_path_factory.mktemp("bench")
    records = load_records([write_records(root / "records", fixture_records())])
    written = report.write_report(records, root / "report", bootstrap_reps=300)
    return root / "report", written.readme.read_text()


def section(text: str, suite: str) -> str:
    """The README section of one suite (reduced protocol)."""
    return text.split(f"## {suite} (reduced protocol)\n")[1].split("\n## ")[0]


def table_row(text: str, first_cell: str) -> list[str]:
    line = next(line for line in text.splitlines() if line.startswith(f"| {first_cell} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def pm(values: list[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values, ddof=1):.1f}"


def test_table_cells_are_the_seed_statistics_of_the_records(built: tuple[Path, str]) -> None:
    text = section(built[1], "table1-mujoco")
    header = table_row(text, "dataset")
    assert header == ["dataset", "behaviour return", "bc", "icq", "omiga"]  # the paper's column order
    datasets = [line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| ") and "-lite" in line.split("|")[1]]
    # Tasks in the published table's order (hopper before ant), qualities expert before medium.
    assert datasets[:4] == ["hopper-3x1-expert-lite", "hopper-3x1-medium-lite", "ant-2x4-expert-lite", "ant-2x4-medium-lite"]
    row = dict(zip(header, table_row(text, "hopper-3x1-medium-lite")))
    for algo in ("bc", "icq"):
        values = [final_return("hopper-3x1-medium-lite", algo, s) for s in SEEDS]
        assert row[algo] == f"{pm(values)} ({np.mean(values) / 10:.1f})"
    omiga = [final_return("hopper-3x1-medium-lite", "omiga", s) for s in SEEDS]
    assert row["omiga"] == f"**{pm(omiga)} ({np.mean(omiga) / 10:.1f})**"  # the best mean of the row
    assert row["behaviour return"] == f"{600.0 * 0.8:.1f}"
    expert = dict(zip(header, table_row(text, "hopper-3x1-expert-lite")))
    assert expert["bc"].endswith("(2 seeds)") and expert["bc"].startswith(pm([final_return("hopper-3x1-expert-lite", "bc", s) for s in SEEDS[:2]]))
    assert dict(zip(header, table_row(text, "ant-2x4-expert-lite")))["icq"] == "-"
    assert "5,000 gradient steps" in text and "3 seeds per cell" in text and "32 evaluation episodes" in text
    assert "Protocol `reduced`" in text


def test_published_numbers_stand_beside_matching_datasets(built: tuple[Path, str]) -> None:
    text = section(built[1], "table1-mujoco")
    published = text.split("Published (different simulator and data)")[1]
    assert "arXiv:2307.11620" in published and "compare with care" in published
    row = table_row(published, "hopper-3x1 medium")
    assert row[1].startswith("hopper-3x1-medium-lite (lite")
    assert row[2:] == ["44.58 ± 20.62", "401.27 ± 199.88", "501.79 ± 14.03", "21.34 ± 24.90", "**1189.26 ± 544.30**"]
    assert table_row(published, "ant-2x4 expert")[2:5] == ["1317.73 ± 286.28", "1042.39 ± 2021.65", "2050.00 ± 11.86"]
    assert "Published" not in section(built[1], "table1-smac")  # no published SMAX table
    assert "Published" not in section(built[1], "alpha")  # one algorithm: no comparison of algorithms


def test_the_published_table_is_complete_and_holds_the_papers_icq_on_halfcheetah_medium_expert() -> None:
    """Table 1 of the paper: 3 tasks x 4 qualities x 5 algorithms, each a mean and a std (the std positive). ICQ on
    HalfCheetah medium-expert is 2833.99 ± 420.32 in the paper; it had been typed in as 2834.99."""
    published = cells.load_published()
    assert list(published["tasks"]) == ["hopper-3x1", "ant-2x4", "halfcheetah-6x1"]
    for qualities in published["tasks"].values():
        assert list(qualities) == ["expert", "medium", "medium-replay", "medium-expert"]
        for values in qualities.values():
            assert list(values) == list(published["columns"])
            assert all(isinstance(v["mean"], float) and v["std"] > 0 for v in values.values())
    assert published["tasks"]["halfcheetah-6x1"]["medium-expert"]["icq"] == {"mean": 2833.99, "std": 420.32}


def test_smax_cells_show_win_rates_and_per_dataset_settings(built: tuple[Path, str]) -> None:
    text = section(built[1], "table1-smac")
    header = table_row(text, "dataset")
    assert header == ["dataset", "behaviour return", "bc", "omiga"]  # alpha 2 on poor is no column of its own
    values = [final_return("smax-6h_vs_8z-poor-lite", "omiga", s) for s in SEEDS]
    wins = [min(1.0, v / 40) for v in values]
    row = dict(zip(header, table_row(text, "smax-6h_vs_8z-poor-lite")))
    assert row["omiga"] == f"**{pm(values)} ({100 * np.mean(wins):.0f}% won)**"
    assert row["behaviour return"] == f"{8.0 * 0.8:.1f} (25% won)"
    assert "- smax-6h_vs_8z-poor-lite, omiga: alpha=2.0" in text
    assert "Interval estimates across datasets\n\nNone: they need normalised scores" in text


def test_figures_are_pngs(built: tuple[Path, str]) -> None:
    out, text = built
    expected = {f"table1-mujoco-reduced/curves/{d}.png" for d in MUJOCO} | {
        f"table1-smac-reduced/curves/{d}.png" for d in SMAX} | {
        "table1-mujoco-reduced/aggregates.png", "alpha-reduced/alpha.png", "alpha-reduced/curves/hopper-3x1-medium-lite.png",
        "ablation-w-reduced/ablation.png", "ablation-w-reduced/curves/ant-2x4-medium-lite.png",
        "precision-reduced/curves/hopper-3x1-medium-lite.png"}
    written = {str(p.relative_to(out)) for p in out.rglob("*.png")}
    assert written == expected
    for name in written:
        assert (out / name).read_bytes()[:8] == PNG
        assert f"]({name})" in text  # embedded in the README
    assert not list(out.rglob("*.tmp"))


def test_alpha_and_ablation_sections_only_where_their_records_are(built: tuple[Path, str]) -> None:
    text = built[1]
    assert "### Alpha" in section(text, "alpha") and "### Alpha" not in section(text, "table1-smac")
    assert "### Ablation of w" in section(text, "ablation-w") and "### Ablation" not in section(text, "table1-mujoco")
    records = cells.prepare(r for r in fixture_records() if r["suite"] == "alpha")
    lines, metric = tables.alpha_lines(records)
    assert metric == "normalised score" and list(lines) == ["hopper-3x1-medium-lite"]
    alphas = [point[0] for point in lines["hopper-3x1-medium-lite"]]
    assert alphas == [0.5, 2.0, 10.0]
    scores = [final_return("hopper-3x1-medium-lite", "omiga", s, -100.0) / 10 for s in SEEDS]
    assert lines["hopper-3x1-medium-lite"][0][1:] == pytest.approx((np.mean(scores), np.std(scores, ddof=1)))


def test_alpha_auto_cells_are_left_off_the_alpha_axis() -> None:
    """An alpha 'auto' cell (the alpha-auto suite) is a table column, not a point of the alpha figure."""
    records = cells.prepare(make_record("alpha-auto", "hopper-3x1-medium-lite", "omiga", s, {"alpha": a})
                            for s in SEEDS for a in ("auto", 1.0, 3.0))
    lines, _ = tables.alpha_lines(records)
    assert [point[0] for point in lines["hopper-3x1-medium-lite"]] == [1.0, 3.0]


def test_interval_estimates_are_reproducible_and_centred_on_the_scores(built: tuple[Path, str]) -> None:
    text = section(built[1], "table1-mujoco")
    records = cells.prepare(r for r in fixture_records() if r["suite"] == "table1-mujoco")
    matrices, datasets, n, left_out = aggregates.score_matrices(records)
    # ant-2x4-expert-lite lacks icq; hopper-3x1-expert-lite's bc cell has 2 seeds, so every cell is cut to 2.
    assert datasets == ["hopper-3x1-expert-lite", "hopper-3x1-medium-lite", "ant-2x4-medium-lite"] and n == 2
    expected = np.mean([final_return(d, "omiga", s) / 10 for d in datasets for s in SEEDS[:2]])
    first = aggregates.interval_estimates(matrices, reps=300)
    assert first == aggregates.interval_estimates(matrices, reps=300)
    point, low, high = first["omiga"]["mean"]
    assert point == pytest.approx(expected) and low <= point <= high
    assert f"| omiga | {first['omiga']['IQM'][0]:.1f} [" in text
    assert "3 datasets where every column has them" in text and "2 lowest seeds" in text
    assert left_out == [] and "Left out" not in text.split("### Interval estimates")[1].split("### ")[0]

    # A column on 1 of the 4 datasets (a sweep under way) is left out and named, not cut every column to 1.
    partial = records + cells.prepare([make_record("table1-mujoco", "ant-2x4-medium-lite", "omiga-w/o-w", s)
                                         for s in SEEDS])
    matrices, datasets, n, left_out = aggregates.score_matrices(partial)
    assert sorted(matrices) == ["bc", "icq", "omiga"] and len(datasets) == 3 and left_out == ["omiga-w/o-w (1 of 4)"]
    # While fewer than 2 datasets are common, the column with the fewest goes (icq: 3 of 4, omiga alone: 2).
    two = [r for r in records if r["dataset"] in ("hopper-3x1-medium-lite", "ant-2x4-expert-lite")]
    matrices, datasets, n, left_out = aggregates.score_matrices(two)
    assert sorted(matrices) == ["bc", "omiga"] and left_out == ["icq (1 of 2)"]


def marl_eval_problems(data: dict[str, Any]) -> list[str]:
    """What marl-eval's data check (``marl_eval.utils.diagnose_data_errors.DiagnoseData.check_data``) would reject,
    restated: per env (keys lower-cased, as marl-eval reads them) the same algorithms on every task, no comma in
    an algorithm's name, the same number of runs of every algorithm on every task, the same number of steps in
    every run and the same metrics in every step (``step_count`` aside); and ``absolute_metrics`` last in a run."""
    def lower(tree: Any) -> Any:
        return {k.lower(): lower(v) for k, v in tree.items()} if isinstance(tree, dict) else tree

    problems = []
    for env, tasks in lower(data).items():
        algorithms = {tuple(sorted(algos)) for algos in tasks.values()}
        runs = {len(seeds) for algos in tasks.values() for seeds in algos.values()}
        steps = {len(run) for algos in tasks.values() for seeds in algos.values() for run in seeds.values()}
        metrics = {tuple(sorted(set(step) - {"step_count"})) for algos in tasks.values() for seeds in algos.values()
                   for run in seeds.values() for step in run.values()}
        last = {list(run)[-1] for algos in tasks.values() for seeds in algos.values() for run in seeds.values()}
        problems += [f"{env}: {what}" for what, bad in (
            ("algorithms differ between tasks", len(algorithms) > 1),
            ("a comma in an algorithm name", any("," in a for algos in algorithms for a in algos)),
            ("run counts differ", len(runs) > 1), ("step counts differ", len(steps) > 1),
            ("metrics differ", len(metrics) > 1), ("absolute_metrics not last", last != {"absolute_metrics"})) if bad]
    return problems


def test_marl_eval_problems_finds_what_marl_eval_rejects() -> None:
    """The restated check rejects a file with an algorithm missing on one task, as marl-eval's does (its message:
    "invalid format for the environment mamujoco"), and each kind of mismatch it looks for."""
    run = {"step_0": {"step_count": 1, "return": [1.0]}, "absolute_metrics": {"return": [1.0]}}
    good = {"mamujoco": {"a": {"x": {"seed_0": run}, "y": {"seed_0": run}}, "b": {"x": {"seed_0": run}, "y": {"seed_0": run}}}}
    assert marl_eval_problems(good) == []
    assert marl_eval_problems({"mamujoco": {**good["mamujoco"], "c": {"x": {"seed_0": run}}}}) == [
        "mamujoco: algorithms differ between tasks"]
    assert marl_eval_problems({"e": {"a": {"x": {"seed_0": run, "seed_1": run}, "y": {"seed_0": run}}}}) == ["e: run counts differ"]
    longer = {"step_1": {"step_count": 2, "return": [1.0]}, **run}
    assert "e: step counts differ" in marl_eval_problems({"e": {"a": {"x": {"seed_0": run, "seed_1": longer}}}})
    wins = {k: {**v, "win_rate": [0.5]} for k, v in run.items()}
    assert marl_eval_problems({"e": {"a": {"x": {"seed_0": run, "seed_1": wins}}}}) == ["e: metrics differ"]
    assert marl_eval_problems({"e": {"a": {"x,1": {"seed_0": run}}}}) == ["e: a comma in an algorithm name"]


def marl_eval_written(out: Path) -> dict[str, dict[str, Any]]:
    return {str(p.relative_to(out)): json.loads(p.read_text()) for p in sorted(out.rglob("marl_eval*.json"))}


def test_each_table_has_a_marl_eval_file_that_passes_marl_evals_checks(built: tuple[Path, str]) -> None:
    """One file per table, never one merged across suites; in each, the cells that pass marl-eval's checks
    together, and the README names what was left out and why."""
    out, text = built
    files = marl_eval_written(out)
    assert set(files) == {f"{table}-reduced/marl_eval.json" for table in
                          ("table1-mujoco", "alpha", "ablation-w", "precision", "table1-smac")}
    assert not (out / "marl_eval.json").exists()
    for name, data in files.items():
        assert marl_eval_problems(data) == [], name
    # table1-mujoco: ant-2x4-expert-lite lacks icq, so it is left out, not icq (on 3 of the 4 datasets); the bc
    # cell of 2 seeds cuts every cell to seeds 0 and 1.
    data = files["table1-mujoco-reduced/marl_eval.json"]
    assert list(data) == ["mamujoco"]
    assert list(data["mamujoco"]) == ["hopper-3x1-expert-lite", "hopper-3x1-medium-lite", "ant-2x4-medium-lite"]
    assert all(list(algos) == ["bc", "icq", "omiga"] and all(list(seeds) == ["seed_0", "seed_1"] for seeds in algos.values())
               for algos in data["mamujoco"].values())
    seed = data["mamujoco"]["hopper-3x1-medium-lite"]["bc"]["seed_1"]
    value = final_return("hopper-3x1-medium-lite", "bc", 1)
    assert seed == {"step_0": {"step_count": 2500, "return": [value / 2]}, "step_1": {"step_count": 5000, "return": [value]},
                    "absolute_metrics": {"return": [value]}}
    mujoco = section(text, "table1-mujoco").split("### marl-eval\n\n")[1].split("\n### ")[0]
    assert mujoco.startswith("`table1-mujoco-reduced/marl_eval.json`: mamujoco: 3 tasks x 3 algorithms x 2 seeds, "
                             "2 evaluations each (steps 2,500 to 5,000).")
    assert "- mamujoco/ant-2x4-expert-lite: lacks icq, which the other tasks have" in mujoco
    assert "- mamujoco/hopper-3x1-medium-lite, omiga: seed(s) 2 (every cell keeps its 2 lowest seeds" in mujoco
    smax = files["table1-smac-reduced/marl_eval.json"]["smax"]["smax-6h_vs_8z-poor-lite"]["omiga"]["seed_2"]
    value = final_return("smax-6h_vs_8z-poor-lite", "omiga", 2)
    assert smax["absolute_metrics"] == {"return": [value], "win_rate": [min(1.0, value / 40)]}
    assert "Left out" not in section(text, "table1-smac").split("### marl-eval")[1].split("### ")[0]


def test_marl_eval_leaves_out_what_breaks_its_checks_and_says_so(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """An algorithm on too few datasets, a cell evaluated at other steps and win rates missing from some runs are
    left out with the reason; a table of two training lengths gets a file per length."""
    records = [make_record("table1-smac", d, a, s) for d in SMAX for a in ("bc", "omiga") for s in SEEDS]
    records += [make_record("table1-smac", "smax-6h_vs_8z-good-lite", "icq", s) for s in SEEDS]   # 1 of 2 datasets
    records = [{**r, "evaluations": [{**e, "win_rate": None} for e in r["evaluations"]]}
               if r["algo"] == "bc" and r["seed"] == 0 else r for r in records]
    shifted = [{**e, "step": e["step"] + 1} for e in records[0]["evaluations"][:1]] + records[0]["evaluations"][1:]
    odd = [{**make_record("table1-smac", "smax-6h_vs_8z-poor-lite", "omiga", s, {"alpha": 3.0}), "evaluations": shifted}
           for s in SEEDS]
    longer = [{**r, "final": {**r["final"], "step": 9000}, "evaluations": [{**r["final"], "step": 9000}]}
              for r in (make_record("table1-smac", d, "omiga", s, {"alpha": 5.0}) for d in SMAX for s in SEEDS)]
    args = parser().parse_args(["report", str(write_records(tmp_path / "records", records + odd + longer)),
                                "--out", str(tmp_path / "out"), "--bootstrap-reps", "20"])
    assert args.func(args) == 0
    files = marl_eval_written(tmp_path / "out")
    assert set(files) == {"table1-smac-reduced/marl_eval-5000-steps.json", "table1-smac-reduced/marl_eval-9000-steps.json"}
    for name, data in files.items():
        assert marl_eval_problems(data) == [], name
    short = files["table1-smac-reduced/marl_eval-5000-steps.json"]["smax"]
    assert list(short) == list(SMAX) and all(list(algos) == ["bc", "omiga"] for algos in short.values())
    assert "win_rate" not in short["smax-6h_vs_8z-poor-lite"]["omiga"]["seed_1"]["step_1"]
    assert list(files["table1-smac-reduced/marl_eval-9000-steps.json"]["smax"]["smax-6h_vs_8z-good-lite"]) == ["omiga alpha=5.0"]
    printed = capsys.readouterr().out.splitlines()
    where = "marl-eval table1-smac-reduced/marl_eval-5000-steps.json leaves out smax"
    assert printed[1:] == [
        f"{where}/smax-6h_vs_8z-poor-lite, omiga alpha=3.0: evaluated at 2 steps (2,501 to 5,000), not at the 2 "
        "(2,500 to 5,000) of the other cells",
        f"{where}/icq: lacks smax-6h_vs_8z-poor-lite, which the other algorithms have",
        f"{where}: win_rate, which 4 of its 36 evaluations lack"]
    text = (tmp_path / "out" / "README.md").read_text()
    assert "- smax/icq: lacks smax-6h_vs_8z-poor-lite, which the other algorithms have" in text and "win_rate, which 4 of its 36 evaluations lack" in text


def test_precision_verdict_follows_welchs_test() -> None:
    def comparison(shift: float) -> dict[str, Any]:
        records = [make_record("precision", "hopper-3x1-medium-lite", "omiga", s, {"compute_dtype": dtype},
                               shift if dtype == "bfloat16" else 0.0) for dtype in cells.DTYPES for s in SEEDS]
        (found,) = statistics.precision_comparisons(cells.prepare(records))
        return found

    close, worse = comparison(3.0), comparison(-500.0)
    fp32, bf16 = close["float32"], close["bfloat16"]
    welch_t = (bf16.mean() - fp32.mean()) / np.sqrt(bf16.var(ddof=1) / 3 + fp32.var(ddof=1) / 3)
    assert close["t"] == pytest.approx(welch_t) and close["difference"] == pytest.approx(3.0)
    assert statistics.verdict(close).startswith("agree within seed noise")
    assert statistics.verdict(worse).startswith("differ beyond seed noise: bfloat16 lower by 500.0")
    records = [{**make_record("precision", "hopper-3x1-medium-lite", "omiga", s, {"compute_dtype": d}, -500.0 * (d == "bfloat16")),
                "iterations_per_s": 140.0 if d == "bfloat16" else 50.0} for d in cells.DTYPES for s in SEEDS]
    text = tables.precision_section(cells.prepare(records))
    assert "Welch's t-test" in text and "- hopper-3x1-medium-lite (omiga): differ beyond seed noise" in text
    assert "| 50 / 140 (2.80x) |" in text   # the training speed of both sides, from the records
    # a ratio of speeds measured on two machines would mostly compare the machines: it is not given
    elsewhere = [{**r, "device": "cpu (cpu, AMD EPYC, no bf16 matrix units, 1 of 2 CPU cores)"}
                 if r["overrides"]["compute_dtype"] == "float32" else r for r in records]
    assert "| 50 / 140 (different devices) |" in tables.precision_section(cells.prepare(elsewhere))
    # a side with a run that trained part of the way in the other dtype compares nothing
    switched = [{**r, "compute_dtypes": [{"from_step": 0, "dtype": "bfloat16"}, {"from_step": 100, "dtype": "float32"}]}
                if r["overrides"]["compute_dtype"] == "bfloat16" and r["seed"] == 0 else r for r in records]
    assert statistics.precision_comparisons(cells.prepare(switched)) == []
    # a side trained before a default changed is not tested against one trained after it
    older = [{**r, "algo_config": {**r["algo_config"], "policy_distribution": "tanh-gaussian"}}
             if r["overrides"]["compute_dtype"] == "float32" else r for r in records]
    (apart,) = statistics.precision_comparisons(cells.prepare(older))
    assert not np.isfinite(apart["p"]) and apart["config_apart"] == {
        "float32": ["policy_distribution tanh-gaussian (now laplace)"], "bfloat16": []}
    text = tables.precision_section(cells.prepare(older))
    assert ("- hopper-3x1-medium-lite (omiga): not compared: the sides trained with different configs besides the "
            "dtype (float32: policy_distribution tanh-gaussian (now laplace); bfloat16: the config the cell trains now)") in text
    assert "| -500.0 | - | - | - | 50 / 140 (2.80x) |" in text
    both_older = [{**r, "algo_config": {**r["algo_config"], "policy_distribution": "tanh-gaussian"}} for r in records]
    assert statistics.verdict(statistics.precision_comparisons(cells.prepare(both_older))[0]).startswith("differ beyond seed noise")


def test_foreign_or_broken_files_stop_with_one_line_naming_them(tmp_path: Path) -> None:
    foreign, broken = tmp_path / "a" / "seed0.json", tmp_path / "b" / "seed0.json"
    foreign.parent.mkdir()
    broken.parent.mkdir()
    foreign.write_text(json.dumps({"hello": 1}))
    broken.write_text("{not json")
    for path in (foreign, broken):
        with pytest.raises(OmigaInputError) as error:
            load_records([path.parent])
        assert str(path) in str(error.value) and "\n" not in str(error.value)
    unknown = tmp_path / "c" / "seed0.json"
    write_record(unknown, {**make_record("table1-mujoco", "hopper-3x1-medium-lite", "bc", 0), "algo": "my-algo"})
    with pytest.raises(OmigaInputError, match=f"^{unknown}: a run of algorithm 'my-algo', which this omiga does not have"):
        load_records([unknown.parent])
    with pytest.raises(OmigaInputError) as error:
        report_cli.read_speed([str(foreign)])
    assert str(error.value).startswith(f"{foreign}: not a speed benchmark record")
    record = make_record("table1-mujoco", "hopper-3x1-medium-lite", "bc", 0)
    with pytest.raises(OmigaInputError, match="two different records"):
        cells.prepare([record, {**record, "final": {**record["final"], "return_mean": 1.0}}])
    assert len(cells.prepare([record, dict(record)])) == 1  # the same record given twice counts once


@pytest.mark.parametrize(("change", "said"), [
    (lambda r: r.update(final={**r["final"], "return_mean": "12.3"}),
     'field final.return_mean: expected a number, got a string "12.3"'),
    (lambda r: r["evaluations"][0].update(step=2500.5), "field evaluations[0].step: expected an integer, got a number 2500.5"),
    (lambda r: r.update(seed=True), "field seed: expected an integer, got a boolean true"),
    (lambda r: r.update(behaviour_return=[1.0]), "field behaviour_return: expected an object, got a list"),
    (lambda r: r.update(evaluations=[]), "field evaluations: expected a list of at least 1 item(s), got 0"),
    (lambda r: r.update(final={k: v for k, v in r["final"].items() if k != "return_std"}), "lacks field final.return_std"),
    (lambda r: r.update(value_check={"metrics": ["q_tot"], "bounds": [0.0], "limits": [0.0, 1.0], "diverged_at": None,
                                     "metric": None, "value": None}),
     "field value_check.bounds: expected a list of at least 2 item(s), got 1"),
])
def test_a_record_with_a_field_of_the_wrong_type_stops_with_one_line_naming_the_file_and_field(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], change: Any, said: str) -> None:
    """A hand-edited or foreign record fails as it is read, not with a traceback deep inside the report."""
    from omiga.cli.main import main

    record = make_record("table1-mujoco", "hopper-3x1-medium-lite", "bc", 0)
    change(record)
    path = tmp_path / "records" / "seed0.json"
    write_record(path, record)
    assert main(["report", str(path.parent), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"omiga: error: {path}: run record {said}\n"
    assert not (tmp_path / "out").exists()   # nothing written


def test_records_as_the_runner_writes_them_pass_the_schema_unchanged(tmp_path: Path) -> None:
    """Fields the schema does not name are kept (a record from a later omiga), a non-finite value check is its
    name, and the record comes back exactly as written."""
    record = {**_with_check(make_record("table1-mujoco", "hopper-3x1-medium-lite", "omiga", 0), 2000, "nan"),
              "a_later_field": {"x": 1}}
    write_record(tmp_path / "seed0.json", record)
    assert load_records([tmp_path]) == [{"schema": "omiga.run/1", **record}]


def test_a_speed_folder_gives_its_records_this_machine_first_then_other_machines_by_name(tmp_path: Path) -> None:
    """``--speed benchmarks/results`` reads every record there, in the order the report's sections take."""
    for name in ("train_speed_zen.json", "train_speed.json", "eval_speed.json", "algorithm_speed.json",
                 "train_speed_arm.json", "notes.txt"):
        (tmp_path / name).write_text("{}")
    names = [Path(path).name for path in report_cli.speed_files(str(tmp_path))]
    assert names == ["train_speed.json", "algorithm_speed.json", "eval_speed.json", "train_speed_arm.json",
                     "train_speed_zen.json"]
    assert report_cli.speed_files(str(tmp_path / "train_speed.json")) == [str(tmp_path / "train_speed.json")]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OmigaInputError, match=f"^{empty}: a folder with no speed benchmark records"):
        report_cli.read_speed([str(empty)])
    with pytest.raises(OmigaInputError, match="not a speed benchmark record"):  # each expanded file is checked
        report_cli.read_speed([str(tmp_path)])


def test_the_header_names_each_device_once_and_speed_sections_say_whether_the_cpu_has_bf16_units() -> None:
    epyc, xeon = ("cpu (cpu, AMD EPYC, no bf16 matrix units, 1 of 2 CPU cores)",
                  "cpu (cpu, Intel(R) Xeon(R) Processor, bf16 matrix units, 1 of 2 CPU cores)")
    records = [{**make_record("table1-mujoco", "hopper-3x1-medium-lite", "bc", 0), "device": f"{epyc}; {xeon}"},
               {**make_record("table1-mujoco", "hopper-3x1-medium-lite", "bc", 1), "device": xeon}]
    assert f"device {epyc}; {xeon}, finished" in report.header(records)   # a resumed cell's two, each once
    speed = json.loads((REPO / "benchmarks" / "results" / "train_speed.json").read_text())
    for recorded, said in ((True, "2 CPUs, bf16 matrix units, JAX"), (False, "2 CPUs, no bf16 matrix units, JAX"),
                           (None, "2 CPUs, JAX")):
        machine = {k: v for k, v in {**speed["machine"], "cpus": 2, "bf16_matrix_units": recorded}.items() if v is not None}
        assert said in speed_tables.speed_section({"train_speed.json": {**speed, "machine": machine}})


def parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="omiga")
    report_cli.register(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_writes_the_report_with_a_speed_section(tmp_path: Path) -> None:
    records = write_records(tmp_path / "records", [r for r in fixture_records() if r["suite"] == "table1-smac"])
    speed = [str(REPO / "benchmarks" / "results" / name) for name in ("train_speed.json", "algorithm_speed.json")]
    evaluation = tmp_path / "eval_speed.json"  # benchmarks/eval_speed.py's layout
    evaluation.write_text(json.dumps({
        "benchmark": "eval_speed", "episodes_per_seed": 32, "rounds": 3, "load_average": [1.0, 1.0, 1.0], "cpu_count": 2,
        "device": "cpu", "commit": "abc", "date": "2026-12-16T00:00:00+00:00",
        "tasks": {"hopper-3x1": {"5": {"env_steps_per_s": 4321.0, "episodes_per_s": 12.5, "mean_episode_length": 346.0,
                                       "seconds": 12.8}}}}))
    args = parser().parse_args(["report", str(records), "--out", str(tmp_path / "out"), "--speed", *speed,
                                str(evaluation), "--bootstrap-reps", "50"])
    assert args.func(args) == 0
    text = (tmp_path / "out" / "README.md").read_text()
    assert "## table1-smac (reduced protocol)" in text
    assert (tmp_path / "out" / "table1-smac-reduced" / "marl_eval.json").is_file()
    algorithms = json.loads(Path(speed[1]).read_text())["shapes"]["ant"]["algorithms"]
    assert f"| cql-ma | {algorithms['cql-ma']['iterations_per_s']['best']:.0f} (" in text
    five = json.loads(Path(speed[0]).read_text())["shapes"]["hopper"]["omiga"]["bfloat16"]["5"]
    assert f"| Hopper 3x1 | bfloat16 | 5 | {five['seed_iterations_per_s']['best']:.0f} |" in text
    assert re.search(r"\| Ant 2x4 \| [\d.]+ \| \d+ \(\d threads\)", text)  # the torch comparison table
    assert "| hopper-3x1 | 5 x 32 | 4,321 | 12.50 | 346 |" in text  # evaluation throughput


def test_cli_checks_its_options(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_:
        parser().parse_args(["report", str(tmp_path), "--bootstrap-reps", "0"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--bootstrap-reps" in err and "must be" in err


def test_precision_says_what_the_test_for_late_drift_found() -> None:
    """Per seed, the mean over the last 3 evaluations minus that over the 3 before, tested against 0 over seeds: a
    flat curve shows no drift, one that climbs 300 on every seed is still moving, noisy changes around 0 (+10, -20,
    +5) show none, and 2 evaluations cannot tell. Two seeds rising by more than 100 and one falling is "no drift
    detected", with each seed's change beside it, never "levelled off"."""
    import scipy.stats

    def cell(dtype: str, curves: list[list[float]]) -> list[dict[str, Any]]:
        records = []
        for s, values in zip(SEEDS, curves):
            record = make_record("precision", "hopper-3x1-medium-lite", "omiga", s, {"compute_dtype": dtype})
            evaluations = [{**record["final"], "step": 1000 * (i + 1), "return_mean": v} for i, v in enumerate(values)]
            records.append({**record, "evaluations": evaluations, "final": evaluations[-1]})
        return records

    flat = cell("float32", [[100.0 + 10 * s] * 6 for s in SEEDS])
    climbing = cell("bfloat16", [[100.0 * (i + 1) + 10 * s for i in range(6)] for s in SEEDS])
    noisy = cell("float32", [[0, 0, 0, 30, 0, 0], [0, 0, 0, 0, 0, -60], [0, 0, 0, 0, 15, 0]])
    assert statistics.late_drift(flat) == (0.0, 1.0, 3, (0.0, 0.0, 0.0))
    assert statistics.late_drift(climbing) == (300.0, 0.0, 3, (300.0, 300.0, 300.0))
    drift = statistics.late_drift(noisy)
    assert drift.mean == pytest.approx(-5 / 3) and drift.p == pytest.approx(scipy.stats.ttest_1samp([10, -20, 5], 0).pvalue)
    assert drift.changes == pytest.approx((10, -20, 5))
    (found,) = statistics.precision_comparisons(cells.prepare(flat + climbing))
    text = statistics.drift_text(found)
    assert "float32: no drift detected (last 3 evaluations +0.0 on the 3 before; per seed +0.0, +0.0, +0.0; p = 1)" in text
    assert "bfloat16: still moving (last 3 evaluations +300.0 on the 3 before; per seed +300.0, +300.0, +300.0; p = 0)" in text
    split = cell("bfloat16", [[0, 0, 0, 150, 150, 150], [0, 0, 0, 120, 120, 120], [0, 0, 0, -200, -200, -200]])
    section = tables.precision_section(cells.prepare(flat + split))
    p_split = scipy.stats.ttest_1samp([150, 120, -200], 0).pvalue
    assert p_split >= statistics.SIGNIFICANCE
    assert f"bfloat16: no drift detected (last 3 evaluations +23.3 on the 3 before; per seed +150.0, +120.0, -200.0; " \
           f"p = {p_split:.3g})" in section
    assert "levelled" not in section
    short = [make_record("precision", "hopper-3x1-medium-lite", "omiga", s, {"compute_dtype": d}) for d in cells.DTYPES for s in SEEDS]
    assert statistics.late_drift(short[:3]) is None
    assert "float32: too few evaluations to tell" in tables.precision_section(cells.prepare(short))


def test_interval_estimates_are_rliables_stratified_bootstrap() -> None:
    """rliable's bootstrap module imports with the pinned versions (with pandas 3, arch 7 fails at import), the
    resamples are drawn per dataset (rows [0, 100] and [100, 0] both average 50, so only a bootstrap within each
    dataset gives the mean any spread), and numpy's global generator is left as it was."""
    import rliable.library  # noqa: F401 (the import is the check)

    np.random.seed(7)
    expected = np.random.random_sample()
    np.random.seed(7)
    (estimate,) = aggregates.interval_estimates({"x": np.array([[0.0, 100.0], [100.0, 0.0]])}, reps=200).values()
    assert np.random.random_sample() == expected
    point, low, high = estimate["mean"]
    assert point == 50.0 and low < 40.0 and high > 60.0


def test_interval_estimates_are_per_training_length(tmp_path: Path) -> None:
    """Two datasets trained 5,000 steps and two trained 1,000,000: each length gets its own estimates, of its own
    datasets only, and its own figure."""
    def lengthened(record: dict[str, Any]) -> dict[str, Any]:
        evaluations = [{**e, "step": e["step"] * 200} for e in record["evaluations"]]
        return {**record, "evaluations": evaluations, "final": evaluations[-1]}

    short = [make_record("table1-mujoco", d, a, s) for d in ("hopper-3x1-expert-lite", "ant-2x4-expert-lite")
             for a in ("bc", "omiga") for s in SEEDS]
    long = [lengthened(make_record("table1-mujoco", d, a, s)) for d in ("hopper-3x1-medium-lite", "ant-2x4-medium-lite")
            for a in ("bc", "omiga") for s in SEEDS]
    text = aggregates.aggregates_text(cells.prepare(short + long), tmp_path, "t", reps=100)
    assert text.startswith("One set per training length (5,000, 1,000,000 gradient steps)")
    first, second = text.split("#### ")[1:]
    assert first.startswith("5,000 gradient steps") and second.startswith("1,000,000 gradient steps")
    assert "(hopper-3x1-expert-lite, ant-2x4-expert-lite)" in first and "medium" not in first
    assert "(hopper-3x1-medium-lite, ant-2x4-medium-lite)" in second and "expert" not in second
    alone = aggregates.interval_estimates(aggregates.score_matrices(cells.prepare(long))[0], reps=100)
    assert f"| omiga | {alone['omiga']['IQM'][0]:.1f} [{alone['omiga']['IQM'][1]:.1f}, " in second
    for name in ("aggregates-5000-steps.png", "aggregates-1000000-steps.png"):
        assert (tmp_path / "t" / name).read_bytes().startswith(PNG) and f"(t/{name})" in text


def test_omiga_is_tested_against_its_data_and_bc_per_dataset() -> None:
    """OMIGA 120 above BC with a seed std near 15 is above both; shifted onto BC it is level with BC; a dataset
    without BC has no row; the p-values are scipy's."""
    import scipy.stats

    records = [make_record("table1-mujoco", "hopper-3x1-medium-lite", a, s) for a in ("bc", "omiga") for s in SEEDS]
    records += [make_record("table1-mujoco", "ant-2x4-medium-lite", "bc", s) for s in SEEDS]
    records += [make_record("table1-mujoco", "ant-2x4-medium-lite", "omiga", s, shift=-120.0) for s in SEEDS]
    records += [make_record("table1-mujoco", "ant-2x4-expert-lite", "omiga", s) for s in SEEDS]
    text = tables.omiga_against_data_and_bc(cells.prepare(records))
    omiga = np.array([final_return("hopper-3x1-medium-lite", "omiga", s) for s in SEEDS])
    p_data = scipy.stats.ttest_1samp(omiga, 0.8 * 600.0).pvalue
    (hopper,) = [line for line in text.splitlines() if line.startswith("| hopper-3x1-medium-lite")]
    assert f"above its data (p = {p_data:.3g})" in hopper and "above BC (p = " in hopper
    (ant,) = [line for line in text.splitlines() if line.startswith("| ant-2x4-medium-lite")]
    assert "level with BC (p = 1.000)" in ant
    assert "ant-2x4-expert-lite" not in text
    assert tables.omiga_against_data_and_bc(cells.prepare(records[-3:])) is None


def test_omiga_and_bc_are_tested_against_the_behaviour_policys_noise_free_return() -> None:
    """The policy column is the best of the registry entry's ``behaviour_policies`` (how many it is the best of
    said), OMIGA and BC are each tested against it with scipy's one-sample t-test; a record whose dataset checksum is
    not the entry's (the dataset was rebuilt since), or an entry without the field, shows ``-``."""
    import scipy.stats

    records = [make_record("table1-mujoco", d, a, s) for d in ("hopper-3x1-medium-lite", "ant-2x4-medium-lite",
                                                                "hopper-3x1-expert-lite")
               for a in ("bc", "omiga") for s in SEEDS]
    checksum = {r["dataset"]: r["dataset_checksum"] for r in records}
    policies = [{"policy": f"hopper-3x1/{q}.policy.msgpack", "episodes": 32, "seed": 0, "mean": mean, "std": 5.0}
                for q, mean in (("a", 300.0), ("b", 700.0))]
    registry = {"datasets": {"hopper-3x1-medium-lite": {"checksum": checksum["hopper-3x1-medium-lite"],
                                                        "behaviour_policies": policies},
                             "hopper-3x1-expert-lite": {"checksum": "1" * 64, "behaviour_policies": policies},
                             "ant-2x4-medium-lite": {"checksum": checksum["ant-2x4-medium-lite"]}}}
    text = tables.omiga_against_data_and_bc(cells.prepare(records), registry)
    header = table_row(text, "dataset")
    assert header[:4] == ["dataset", "steps", "data", "policy"] and header[-3:] == ["OMIGA vs policy", "OMIGA vs BC", "BC vs policy"]
    hopper = dict(zip(header, table_row(text, "hopper-3x1-medium-lite")))
    assert hopper["policy"] == "700.0 (best of 2)"
    for algo, column in (("omiga", "OMIGA vs policy"), ("bc", "BC vs policy")):
        seeds = np.array([final_return("hopper-3x1-medium-lite", algo, s) for s in SEEDS])
        p = scipy.stats.ttest_1samp(seeds, 700.0).pvalue
        word = "above" if seeds.mean() > 700.0 and p < 0.05 else "below" if p < 0.05 else "level with"
        assert hopper[column] == (f"{word} its policy (p = {p:.3g})" if p < 0.05 else f"level with its policy (p = {p:.3f})")
    assert hopper["BC vs policy"].startswith("below its policy")   # BC's 600 + 7 s^2 against 700
    for dataset in ("hopper-3x1-expert-lite", "ant-2x4-medium-lite"):   # rebuilt since; not measured
        shown = dict(zip(header, table_row(text, dataset)))
        assert [shown[c] for c in ("policy", "OMIGA vs policy", "BC vs policy")] == ["-", "-", "-"]
        assert shown["OMIGA vs data"].startswith(("above", "below", "level"))
    one = {"datasets": {"hopper-3x1-medium-lite": {"checksum": checksum["hopper-3x1-medium-lite"],
                                                   "behaviour_policies": policies[:1]}}}
    assert table_row(tables.omiga_against_data_and_bc(cells.prepare(records), one), "hopper-3x1-medium-lite")[3] == "300.0"


def test_committed_report_is_the_one_the_committed_records_generate(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """results/report is never edited by hand: regenerated from results/records (as ``make report`` does, with the
    speed files by their repository-relative paths), its README and marl-eval files come out byte for byte, and
    each of those files passes marl-eval's checks."""
    monkeypatch.chdir(REPO)
    speed = report_cli.read_speed(["benchmarks/results"])
    written = report.write_report(load_records(["results/records"]), tmp_path, speed)
    committed = REPO / "results" / "report"
    assert written.readme.read_text() == (committed / "README.md").read_text(), "results/report is stale: run `make report`"
    names = sorted(file.name for file in written.marl_eval)
    assert names == sorted(str(p.relative_to(committed)) for p in committed.rglob("marl_eval*.json"))
    for name in names:
        assert (tmp_path / name).read_bytes() == (committed / name).read_bytes(), name
        assert marl_eval_problems(json.loads((committed / name).read_text())) == [], name


def test_generated_doc_tables_are_the_ones_benchmarks_report_generates() -> None:
    """The tables of benchmarks/README.md, docs/algorithms/README.md, docs/algorithms/omiga.md, docs/algorithms/policy.md, docs/smax.md and
    docs/datasets/diagnostic-game.md are generated from the committed speed files and records by benchmarks/report.py,
    never edited by hand."""
    module = load_script(REPO / "benchmarks" / "report.py", "benchmarks_report")
    generated = module.blocks()
    assert {path.name for path in generated} == {"README.md", "smax.md", "omiga.md", "diagnostic-game.md", "policy.md"}
    assert len(generated) == 6
    for path, blocks in generated.items():
        assert module.rendered(path, blocks) == path.read_text(), f"{path} is stale: run benchmarks/report.py --write"


def test_cells_trained_with_an_earlier_config_are_marked_and_listed_under_their_table(tmp_path: Path) -> None:
    """A record from before a default changed (here the continuous policy, tanh-Gaussian before) is what the
    next sweep trains again: its cell carries the mark and the note under the table says how it differs."""
    current = [make_record("ablation-w", "hopper-3x1-medium-lite", "omiga", seed) for seed in SEEDS]
    earlier = [{**r, "algo_config": {**r["algo_config"], "policy_distribution": "tanh-gaussian"}} for r in current]
    mixed = cells.prepare(earlier[:1] + current[1:] + [make_record("ablation-w", "hopper-3x1-medium-lite", "bc", s)
                                                        for s in SEEDS])
    (row,) = [line for line in tables.results_table(mixed).splitlines() if line.startswith("| hopper")]
    shown = dict(zip(cells.column_order(mixed), (cell.strip("*") for cell in row.strip("| ").split(" | ")[2:])))
    assert shown["omiga"].endswith(f" {cells.STALE_MARK}") and cells.STALE_MARK not in shown["bc"]
    assert tables.stale_text(mixed).endswith(
        "\n\n- hopper-3x1-medium-lite, omiga: policy_distribution tanh-gaussian (now laplace)")
    assert tables.ablation_bars(mixed)[2] == {"bc": [False], "omiga": [True]}  # hatched in the ablation figure
    (versus,) = [line for line in tables.omiga_against_data_and_bc(mixed).splitlines() if line.startswith("| hopper")]
    omiga_cell, bc_cell = versus.strip("| ").split(" | ")[4:6]
    assert omiga_cell.endswith(f" {cells.STALE_MARK}") and cells.STALE_MARK not in bc_cell
    two_datasets = cells.prepare(mixed + [make_record("ablation-w", "ant-2x4-medium-lite", algo, seed)
                                           for algo in ("bc", "omiga") for seed in SEEDS])
    text = aggregates._aggregates_of(two_datasets, tmp_path, "aggregates.png", "title", reps=20)
    assert "1 of these 4 cells are stale" in text and "pooled with the current ones" in text
    all_stale = cells.prepare([{**r, "algo_config": {**r["algo_config"], "policy_distribution": "tanh-gaussian"}}
                                for r in two_datasets if r["algo"] == "omiga"])
    assert "All 2 of these cells are stale" in aggregates._aggregates_of(all_stale, tmp_path, "s.png", "title", reps=20)
    assert "stale" not in aggregates._aggregates_of(cells.prepare(two_datasets[3:]), tmp_path, "a.png", "title", reps=20)
    assert tables.stale_text(cells.prepare(current)) is None
    assert cells.STALE_MARK not in tables.results_table(cells.prepare(current))
    current_versus = cells.prepare(current + [make_record("ablation-w", "hopper-3x1-medium-lite", "bc", s) for s in SEEDS])
    assert cells.STALE_MARK not in tables.omiga_against_data_and_bc(current_versus)
    renamed = {**current[0], "overrides": {"no_such_field": 1}, "cell": "hopper-3x1-medium-lite/omiga+no_such_field=1"}
    (difference,) = cells.stale_differences(renamed)
    assert difference.startswith("overrides no longer valid (") and "no_such_field" in difference


def test_the_protocol_names_the_matmul_dtype_each_column_used():
    """'auto' resolves per machine, so a column's label does not say its dtype: the protocol line does, per
    column where the runs differ."""
    def run(algo: str, seed: int, dtype: str) -> dict[str, Any]:
        return {**make_record("table1-mujoco", "hopper-3x1-medium-lite", algo, seed), "algo_config": {"compute_dtype": dtype}}

    uniform = cells.prepare([run("omiga", s, "float32") for s in SEEDS])
    assert "Matmuls in float32 in every run." in tables.protocol_text(uniform)
    mixed = cells.prepare([run("omiga", 0, "float32"), run("omiga", 1, "bfloat16"), run("omiga", 2, "bfloat16"),
                            run("bc", 0, "float32")])
    text = tables.protocol_text(mixed)
    assert "- omiga: bfloat16 (2), float32 (1)" in text and "- bc: float32 (1)" in text
    # an 'auto' run resumed on another kind of machine trained in stretches (compute_dtypes), and says so
    stretches = [{"from_step": 0, "dtype": "bfloat16"}, {"from_step": 560_000, "dtype": "float32"}]
    resumed = cells.prepare([{**run("omiga", 0, "float32"), "compute_dtypes": stretches}, run("omiga", 1, "float32")])
    assert "- omiga: bfloat16 to step 560,000, then float32 (1), float32 (1)" in tables.protocol_text(resumed)


def test_the_protocol_names_the_policy_distribution_each_column_fitted():
    """A record without ``policy_distribution`` fitted a tanh-Gaussian (BEHAVIOUR_BEFORE); SMAX runs and algorithms
    without the field (OMAR) have none to name."""
    def run(algo: str, seed: int, config: dict[str, Any], dataset: str = "hopper-3x1-medium-lite") -> dict[str, Any]:
        return {**make_record("table1-mujoco", dataset, algo, seed), "algo_config": config}

    mixed = cells.prepare([run("omiga", 0, {}), run("omiga", 1, {"policy_distribution": "gaussian"}),
                            run("bc", 0, {"policy_distribution": "gaussian"}), run("omar", 0, {}),
                            run("bc", 1, {}, dataset="smax-6h_vs_8z-good-lite")])
    text = tables.policy_text(mixed)
    assert "- omiga: gaussian (1), tanh-gaussian (1)" in text and "- bc: gaussian (1)" in text
    assert "omar" not in text
    uniform = cells.prepare([run("bc", s, {"policy_distribution": "gaussian"}) for s in SEEDS] + [run("omar", 0, {})])
    assert tables.policy_text(uniform) == "Continuous policies: gaussian in every run that has one."
    assert tables.policy_text(cells.prepare([run("omar", 0, {})])) == ""


def test_the_report_says_which_cells_trained_with_the_papers_setting_for_their_dataset():
    """alpha 2 on 6h_vs_8z-poor applies by itself: a cell that used it says so, one recorded before it applied
    is named as not using it."""
    def run(dataset: str, seed: int, alpha: float) -> dict[str, Any]:
        return {**make_record("table1-smac", dataset, "omiga", seed), "algo_config": {"alpha": alpha}}

    applied = cells.prepare([run("smax-6h_vs_8z-poor-lite", s, 2.0) for s in SEEDS] +
                             [run("smax-6h_vs_8z-good-lite", s, 10.0) for s in SEEDS])
    assert tables.paper_settings_text(applied).endswith("\n\n- smax-6h_vs_8z-poor-lite, omiga: alpha=2.0")
    stale = cells.prepare([run("smax-6h_vs_8z-poor-lite", s, 10.0) for s in SEEDS])
    assert "omiga: alpha=10.0, not the paper's 2.0 (recorded before that setting applied)" in tables.paper_settings_text(stale)
    assert tables.paper_settings_text(cells.prepare([run("smax-6h_vs_8z-good-lite", 0, 10.0)])) == ""


def _with_check(record: dict[str, Any], diverged_at: int | None = None, value: float | None = None) -> dict[str, Any]:
    return {**record, "value_check": {"metrics": ["q_tot"], "bounds": [0.0, 400.0], "limits": [-40.0, 440.0],
                                      "diverged_at": diverged_at, "metric": None if diverged_at is None else "q_tot",
                                      "value": value}}


def test_seeds_whose_critic_diverged_are_marked_and_listed_under_their_table() -> None:
    """A seed whose return estimate left the bounds of its rewards marks its cell, in the table and against the
    data, and is listed with the step and the estimate; records without the check are counted, not guessed."""
    omiga = [_with_check(make_record("ablation-w", "hopper-3x1-medium-lite", "omiga", s),
                         *((668_000, 475.9) if s == 1 else ())) for s in SEEDS]
    bc = [make_record("ablation-w", "hopper-3x1-medium-lite", "bc", s) for s in SEEDS]
    records = cells.prepare(omiga + bc)
    (row,) = [line for line in tables.results_table(records).splitlines() if line.startswith("| hopper")]
    shown = dict(zip(cells.column_order(records), (cell.strip("*") for cell in row.strip("| ").split(" | ")[2:])))
    assert shown["omiga"].endswith(f" {cells.DIVERGED_MARK}") and cells.DIVERGED_MARK not in shown["bc"]
    text = tables.divergence_text(records)
    assert "1 of the 3 seeds checked diverged (3 more have no check: no critic, or recorded before" in text
    assert "by more than 10% of their width" in text  # the margin the records' limits were drawn with
    final = final_return("hopper-3x1-medium-lite", "omiga", 1)
    assert text.endswith(f":\n\n- hopper-3x1-medium-lite, omiga, seed 1: mean q_tot 475.9 at step 668,000, bounds "
                         f"[0.0, 400.0]; final return {final:.1f}")
    (versus,) = [line for line in tables.omiga_against_data_and_bc(records).splitlines() if line.startswith("| hopper")]
    omiga_cell, bc_cell = versus.strip("| ").split(" | ")[4:6]
    assert omiga_cell.endswith(f" {cells.DIVERGED_MARK}") and cells.DIVERGED_MARK not in bc_cell

    healthy = cells.prepare([_with_check(r) for r in omiga] + bc)
    assert cells.DIVERGED_MARK not in tables.results_table(healthy)
    assert "0 of the 3 seeds checked diverged (3 more" in tables.divergence_text(healthy)
    assert tables.divergence_text(cells.prepare(bc)) is None
    wider = {**omiga[1], "value_check": {**omiga[1]["value_check"], "limits": [-100.0, 500.0]}}
    assert "by more than 10% or 25% of their width" in tables.divergence_text(cells.prepare([omiga[0], wider]))
    non_finite = cells.prepare([_with_check(omiga[0], 2000, "nan")])
    assert tables.divergence_text(non_finite).splitlines()[-1].startswith("- hopper-3x1-medium-lite, omiga, seed 0: "
                                                                         "mean q_tot nan at step 2,000")
