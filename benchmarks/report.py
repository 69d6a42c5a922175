"""Render the benchmark records as the markdown tables of benchmarks/README.md, docs/algorithms/README.md, omiga.md,
docs/smax.md and docs/datasets/diagnostic-game.md (never typed by hand): the speed benchmarks' JSON here, the
authors-comparison records, and the run records of ``omiga bench baselines``, ``table1-smac``, ``mixed-smac`` and
``diagnostic`` under results/records.

    python benchmarks/report.py            # print the tables
    python benchmarks/report.py --write    # replace the generated blocks in those files
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import re
from pathlib import Path

from omiga.bench.records import load_records
from omiga.bench.cells import prepare
from omiga.bench.tables import CELLS_TEXT, paper_settings_text, protocol_text, results_table
from omiga.bench.speed_tables import against_table, algorithm_speed_table, speed_table

HERE = Path(__file__).resolve().parent
SMAX_DOC = HERE.parent / "docs" / "smax.md"
ALGORITHMS_README = HERE.parent / "docs" / "algorithms" / "README.md"
OMIGA_DOC = HERE.parent / "docs" / "algorithms" / "omiga.md"
GAME_DOC = HERE.parent / "docs" / "datasets" / "diagnostic-game.md"
POLICY_DOC = HERE.parent / "docs" / "algorithms" / "policy.md"
RECORDS = HERE.parent / "results" / "records"   # `omiga bench` writes them


def suite_table(records_dir: Path, suites: tuple[str, ...], smax: bool) -> str | None:
    """The reduced-protocol records of ``suites``, their SMAX or their MuJoCo rows, as one table in
    ``omiga report``'s layout; None while there are none."""
    paths = [p for suite in suites for p in sorted((records_dir / suite / "reduced").rglob("*.json"))]
    if not paths:
        return None
    rows = [r for r in prepare(load_records(paths)) if (r["env"] == "smax") == smax]
    parts = [protocol_text(rows), results_table(rows), paper_settings_text(rows), CELLS_TEXT]
    return "\n\n".join(part for part in parts if part) if rows else None


def blocks() -> dict[Path, dict[str, str]]:
    """Generated tables per target file: {file: {block name: markdown}}."""
    results = HERE / "results"
    # train_speed.json (the project's reference machine) and train_speed_<machine>.json from other CPUs,
    # each into the README block named after its file
    readme = {path.stem: speed_table(json.loads(path.read_text())) for path in sorted(results.glob("train_speed*.json"))}
    # algorithm_speed.json and algorithm_speed_<name>.json (e.g. a run --against an earlier commit), likewise
    for path in sorted(results.glob("algorithm_speed*.json")):
        record = json.loads(path.read_text())
        readme[path.stem] = algorithm_speed_table(record) + ("\n\n" + against_table(record) if "against" in record else "")
    out = {HERE / "README.md": readme}
    for target, block, suites, smax in ((ALGORITHMS_README, "baselines", ("baselines",), False),
                                        (SMAX_DOC, "smax_results", ("baselines",), True),
                                        (SMAX_DOC, "smax_table1", ("table1-smac", "mixed-smac"), True),
                                        (GAME_DOC, "diagnostic", ("diagnostic",), False),
                                        (POLICY_DOC, "policy", ("policy",), False)):
        table = suite_table(RECORDS, suites, smax)
        out.setdefault(target, {})[block] = table or (f"No records yet: `omiga bench {' / '.join(suites)} --protocol reduced` "
                                                      "writes them.")
    out.setdefault(SMAX_DOC, {})["smax_levels"] = smax_levels_table(HERE.parent / "omiga" / "registry" / "checkpoints")
    out.setdefault(OMIGA_DOC, {})["authors_comparison"] = _authors_comparison().table(HERE.parent / "results" / "authors-comparison").rstrip("\n")
    return out


def smax_levels_table(checkpoints: Path) -> str:
    """Per SMAX map, from its ``selection.json`` and ``training.csv`` (scripts/behaviour/make_smax_registry.py):
    the behaviour run, how long it trained, the best policy evaluated and the policy chosen per quality level,
    or that the level was not reached."""
    lines = ["| map | behaviour run (trainer) | env steps trained | policies evaluated | best policy: return (win rate) "
             "| good | medium | poor |", "|---|---|---:|---:|---|---|---|---|"]
    for folder in sorted(checkpoints.glob("smax-*")):
        selection = json.loads((folder / "selection.json").read_text())
        with (folder / "training.csv").open() as f:
            trained = int(list(csv.DictReader(f))[-1]["env_steps"])
        best = max(selection["policies"], key=lambda r: r["return_mean"])
        levels = [f"{row['return_mean']:.1f} (step {row['step']:,})" if (row := selection["chosen"].get(q)) else "not reached"
                  for q in ("good", "medium", "poor")]
        run = f"{selection['run']} ({selection['trainer']}{', rescored' if selection.get('rescored') else ''})"
        lines.append(f"| {folder.name} | {run} | {trained:,} | {len(selection['policies'])} | "
                     f"{best['return_mean']:.1f} ({100 * best['win_rate']:.0f}%) | " + " | ".join(levels) + " |")
    return ("Returns on SMAC's reward of sampled-action rollouts, "
            f"{selection['select_episodes']} episodes per policy; a level's bin: poor < 10, medium 10 to 15, good >= 15. "
            "*rescored*: the committed policies of an earlier run selected again under SMAC's reward (that run's "
            "training.csv holds returns on the reward it trained with).\n\n" + "\n".join(lines))


def _authors_comparison():
    """benchmarks/authors_comparison.py (a script beside this one, not a package module), for its record table."""
    spec = importlib.util.spec_from_file_location("authors_comparison", HERE / "authors_comparison.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rendered(path: Path, generated: dict[str, str]) -> str:
    """The text of ``path`` with its generated blocks replaced by ``generated`` (a test checks the committed
    files are already so)."""
    text = path.read_text()
    for name, table in generated.items():
        pattern = re.compile(rf"(<!-- generated:{name} -->\n)(?:.*?\n)?(<!-- /generated:{name} -->)", re.S)
        if not pattern.search(text):
            raise SystemExit(f"{path}: no '<!-- generated:{name} -->' block")
        text = pattern.sub(lambda m: m.group(1) + table + "\n" + m.group(2), text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="update the generated blocks of the target files")
    args = parser.parse_args()
    for path, generated in blocks().items():
        if args.write:
            path.write_text(rendered(path, generated))
        else:
            print("\n\n".join(generated.values()))


if __name__ == "__main__":
    main()
