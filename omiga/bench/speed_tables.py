"""Markdown tables of the speed benchmarks' JSON records (``benchmarks/results/train_speed.json`` and
``algorithm_speed.json``, written by ``benchmarks/train_speed.py``, and ``eval_speed.json``, written by
``benchmarks/eval_speed.py``), shared by ``benchmarks/report.py`` and ``omiga report`` (:func:`speed_section`).

The two train-speed files hold ``shapes: {shape: {...}}``; each shape has ``omiga: {dtype: {seeds in batch:
{...}}}`` and, in ``train_speed.json``, ``torch_reference`` (the same update in PyTorch), in
``algorithm_speed.json`` ``algorithms`` (every algorithm's float32 it/s and XLA-counted FLOPs next to OMIGA's).
"""

from __future__ import annotations

from typing import Any

from omiga.bench.cells import DTYPES

SHAPE_NAMES = {"ant": "Ant 2x4", "hopper": "Hopper 3x1", "halfcheetah": "HalfCheetah 6x1"}


def speed_table(record: dict[str, Any]) -> str:
    """OMIGA against the PyTorch reference per shape: float32 and bfloat16 it/s of one seed, speed-ups over the
    reference and over the authors' published it/s, and the seed-updates/s of 5 vmapped seeds."""
    rows = [("| shape | GFLOP / update | torch reference, this run | authors' code (published) | omiga float32 it/s | "
             "vs reference / vs published | omiga bfloat16 it/s | vs reference / vs published | "
             "5 vmapped seeds, seed-updates/s (fp32 / bf16) |"), "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for key, shape in record["shapes"].items():
        torch_ref = shape["torch_reference"]
        one = {dt: shape["omiga"][dt]["1"] for dt in DTYPES}
        five = {dt: shape["omiga"][dt].get("5") for dt in DTYPES}
        vmapped = " / ".join(f"{five[dt]['seed_iterations_per_s']['best']:.0f}" if five[dt] else "-" for dt in five)
        cells = [SHAPE_NAMES.get(key, key), f"{shape['flops_per_iteration']['total'] / 1e9:.3f}",
                 f"{torch_ref['best']:.0f} ({torch_ref['threads']} threads)", f"{shape['published_authors_torch_it_per_s']:.0f}"]
        for dt in DTYPES:
            cells += [f"**{one[dt]['iterations_per_s_per_seed']['best']:.0f}**",
                      f"{one[dt]['speedup_vs_torch']:.2f}x / {one[dt]['speedup_vs_published_torch']:.2f}x"]
        rows.append("| " + " | ".join(cells + [vmapped]) + " |")
    return "\n".join(rows)


def algorithm_speed_table(record: dict[str, Any]) -> str:
    """Every algorithm next to OMIGA: float32, 1 seed, it/s and XLA-counted GFLOP per update, same run."""
    shapes = [k for k, shape in record["shapes"].items() if "algorithms" in shape]
    algos = list(record["shapes"][shapes[0]]["algorithms"]) if shapes else []
    head = "| algorithm | " + " | ".join(f"{SHAPE_NAMES.get(k, k)} it/s (vs omiga) | GFLOP / update (vs omiga)" for k in shapes) + " |"
    rows = [head, "|---|" + "---:|---:|" * len(shapes)]
    for algo in algos:
        cells = [algo]
        for key in shapes:
            m = record["shapes"][key]["algorithms"][algo]
            cells += [f"{m['iterations_per_s']['best']:.0f} ({m['speed_vs_omiga']:.2f}x)",
                      f"{m['xla_flops_per_update'] / 1e9:.3f} ({m['flops_vs_omiga']:.2f}x)"]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def against_table(record: dict[str, Any]) -> str:
    """A run with ``--against``: each algorithm's float32 it/s and XLA-counted GFLOP per update in this checkout and
    in the worker's (another checkout and/or other XLA flags), measured in the same rounds, with the ratio of the
    best rounds and the median of the rounds' ratios."""
    against = record["against"]
    shapes = [k for k, shape in record["shapes"].items() if "algorithms" in shape]
    algos = list(record["shapes"][shapes[0]]["algorithms"]) if shapes else []
    flags = lambda value: f"`{value}`" if value else "none"
    intro = (f"This run's code (commit {str(record['git']['commit'])[:10]}, XLA_FLAGS {flags(record['machine']['env']['XLA_FLAGS'])}) "
             f"against {against['code']} (commit {str(against['git']['commit'])[:10]}, XLA_FLAGS {flags(against['xla_flags'])}); "
             "it/s: best round, this / against (best over best; median of the rounds' ratios):")
    head = "| algorithm | " + " | ".join(f"{SHAPE_NAMES.get(k, k)} it/s | GFLOP / update" for k in shapes) + " |"
    rows = [intro, "", head, "|---|" + "---:|---:|" * len(shapes)]
    for algo in algos:
        cells = [algo]
        for key in shapes:
            m = record["shapes"][key]["algorithms"][algo]
            a = m["against"]
            cells += [f"{m['iterations_per_s']['best']:.1f} / {a['iterations_per_s']['best']:.1f} "
                      f"({a['ratio']['best']:.2f}x; {a['ratio']['median_of_rounds']:.2f}x)",
                      f"{m['xla_flops_per_update'] / 1e9:.2f} / {a['xla_flops_per_update'] / 1e9:.2f}"]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def seeds_batch_table(record: dict[str, Any]) -> str:
    """OMIGA's throughput per shape, compute dtype and number of seeds trained together (vmapped): seed-updates/s
    (all seeds' gradient steps per second), it/s of each seed, and the seed-updates/s relative to one seed."""
    rows = ["| shape | dtype | seeds in batch | seed-updates/s | it/s per seed | vs 1 seed |", "|---|---|---:|---:|---:|---:|"]
    for key, shape in record["shapes"].items():
        for dtype, batches in shape["omiga"].items():
            single = batches.get("1")
            for seeds, run in batches.items():
                total = run["seed_iterations_per_s"]["best"]
                ratio = f"{total / single['seed_iterations_per_s']['best']:.2f}x" if single else "-"
                rows.append(f"| {SHAPE_NAMES.get(key, key)} | {dtype} | {seeds} | {total:.0f} | "
                            f"{run['iterations_per_s_per_seed']['best']:.0f} | {ratio} |")
    return "\n".join(rows)


def eval_speed_table(record: dict[str, Any]) -> str:
    """``benchmarks/eval_speed.py``'s record: environment steps and episodes per second of the evaluator, per task
    and number of seeds evaluated together (episodes per second at the measured mean episode length)."""
    rows = ["| task | seeds x episodes | env-steps/s | episodes/s | mean episode length |", "|---|---:|---:|---:|---:|"]
    for task, by_seeds in record["tasks"].items():
        for seeds, row in by_seeds.items():
            rows.append(f"| {task} | {seeds} x {record['episodes_per_seed']} | {row['env_steps_per_s']:,.0f} | "
                        f"{row['episodes_per_s']:.2f} | {row['mean_episode_length']:.0f} |")
    return "\n".join(rows)


def speed_section(speed: dict[str, dict[str, Any]]) -> str:
    """The speed benchmarks' tables, per given JSON record (name: record), from its own numbers."""
    parts = ["## Speed"]
    for source, record in speed.items():
        if record.get("benchmark") == "eval_speed":
            parts += [f"### {source}",
                      (f"Evaluation throughput measured {record['date']} at commit {str(record['commit'])[:12]} on "
                       f"{record['cpu_count']} CPUs ({record['device']}), load average "
                       f"{', '.join(f'{x:.1f}' for x in record['load_average'])}; best of {record['rounds']} rounds. "
                       "Untrained policies end some episodes early: env-steps/s is the figure that carries over."),
                      eval_speed_table(record)]
            continue
        machine = record.get("machine", {})
        commit = str(record.get("git", {}).get("commit", "unrecorded"))[:12]
        devices = ", ".join(machine.get("jax_devices", [])) or "unrecorded"
        # one CPU model name covers machines with and without bf16 matrix units (this project's two AMD EPYC
        # kinds); files measured before train_speed.py recorded them say neither
        units = {True: ", bf16 matrix units", False: ", no bf16 matrix units"}.get(machine.get("bf16_matrix_units"), "")
        parts += [f"### {source}",
                  (f"Measured {record.get('date_utc', 'at an unrecorded time')} at commit {commit} on "
                   f"{machine.get('cpu', 'an unrecorded CPU')} ({machine.get('cpus', '?')} CPUs{units}, JAX devices {devices}); "
                   "best of the measured rounds.")]
        shapes = record["shapes"].values()
        if all("torch_reference" in s and set(DTYPES) <= s["omiga"].keys() for s in shapes):
            parts += ["OMIGA's update against the PyTorch reference (it/s per seed):", speed_table(record)]
        # the benchmark always times omiga's own row; a table of that row alone (--algos '') says nothing new
        if any(len(s.get("algorithms", {})) > 1 for s in shapes):
            parts += ["Every algorithm's update (float32, one seed):", algorithm_speed_table(record)]
        if "against" in record:
            parts += [against_table(record)]
        parts += ["Seeds trained together (vmapped):", seeds_batch_table(record)]
    return "\n\n".join(parts)
