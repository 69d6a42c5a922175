"""Render the benchmark records as the markdown tables of benchmarks/README.md (never typed by hand).

    python benchmarks/report.py            # print the tables
    python benchmarks/report.py --write    # replace the generated blocks in benchmarks/README.md
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHAPE_NAMES = {"ant": "Ant 2x4", "hopper": "Hopper 3x1", "halfcheetah": "HalfCheetah 6x1"}


def speed_table(record: dict) -> str:
    rows = ["| shape | GFLOP / update | torch reference, this run | authors' code (published) | omiga float32 it/s | "
            "vs reference / vs published | omiga bfloat16 it/s | vs reference / vs published | "
            "5 vmapped seeds, seed-updates/s (fp32 / bf16) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for key, shape in record["shapes"].items():
        torch_ref = shape["torch_reference"]
        one = {dt: shape["omiga"][dt]["1"] for dt in ("float32", "bfloat16")}
        five = {dt: shape["omiga"][dt].get("5") for dt in ("float32", "bfloat16")}
        vmapped = " / ".join(f"{five[dt]['seed_iterations_per_s']['best']:.0f}" if five[dt] else "-" for dt in five)
        cells = [SHAPE_NAMES.get(key, key), f"{shape['flops_per_iteration']['total'] / 1e9:.3f}",
                 f"{torch_ref['best']:.0f} ({torch_ref['threads']} threads)", f"{shape['published_authors_torch_it_per_s']:.0f}"]
        for dt in ("float32", "bfloat16"):
            cells += [f"**{one[dt]['iterations_per_s_per_seed']['best']:.0f}**",
                      f"{one[dt]['speedup_vs_torch']:.2f}x / {one[dt]['speedup_vs_published_torch']:.2f}x"]
        rows.append("| " + " | ".join(cells + [vmapped]) + " |")
    return "\n".join(rows)


def mixed_precision_table(records: list[dict]) -> str:
    rows = ["| dataset | steps | seeds | float32 final return | bfloat16 final return | difference | Welch t |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for r in records:
        fp32, bf16 = (r["runs"][dt]["final_return_per_seed"] for dt in ("float32", "bfloat16"))
        mean = lambda xs: sum(xs) / len(xs)
        rows.append(f"| {r['dataset']} | {r['steps']} | {len(r['seeds'])} | {mean(fp32):.0f} +- {r['seed_std']['float32']:.0f} | "
                    f"{mean(bf16):.0f} +- {r['seed_std']['bfloat16']:.0f} | {r['difference_of_means']:+.0f} | {r['welch_t']:+.2f} |")
    return "\n".join(rows)


def blocks() -> dict[str, str]:
    results = HERE / "results"
    out = {"train_speed": speed_table(json.loads((results / "train_speed.json").read_text()))}
    mixed = [json.loads(p.read_text()) for p in sorted(results.glob("mixed_precision_*.json"))]
    if mixed:
        out["mixed_precision"] = mixed_precision_table(mixed)
    return out


def write_readme(path: Path, generated: dict[str, str]) -> None:
    text = path.read_text()
    for name, table in generated.items():
        pattern = re.compile(rf"(<!-- generated:{name} -->\n).*?(\n<!-- /generated:{name} -->)", re.S)
        if not pattern.search(text):
            raise SystemExit(f"{path}: no '<!-- generated:{name} -->' block")
        text = pattern.sub(lambda m: m.group(1) + table + m.group(2), text)
    path.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="update the generated blocks of benchmarks/README.md")
    args = parser.parse_args()
    generated = blocks()
    if args.write:
        write_readme(HERE / "README.md", generated)
    else:
        print("\n\n".join(generated.values()))


if __name__ == "__main__":
    main()
