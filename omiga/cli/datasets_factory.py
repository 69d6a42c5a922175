"""``omiga datasets build | list | mix``: the registry datasets, rebuilt from committed behaviour policies.

``omiga.cli.datasets`` calls :func:`register_factory` with its sub-parsers.
"""

from __future__ import annotations

import time
from pathlib import Path

from omiga.errors import OmigaInputError


def register_factory(datasets_subparsers) -> None:
    b = datasets_subparsers.add_parser("build", help="rebuild registry datasets into the cache ($OMIGA_DATA_DIR)")
    b.add_argument("names", nargs="+", metavar="NAME", help="registry name(s), e.g. hopper-3x1-medium, or 'all' / 'all-lite'")
    b.add_argument("--force", action="store_true", help="rebuild even if a verified cached file exists")
    b.add_argument("--no-verify", action="store_true", help="accept a build that is neither identical nor equivalent to the registry's")
    b.add_argument("--out-dir", default=None, help="write here instead of the cache folder")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=run_build)

    ls = datasets_subparsers.add_parser("list", help="every known dataset with size and return statistics")
    ls.add_argument("--task", default=None, help="only this task, e.g. hopper-3x1")
    ls.set_defaults(func=run_list)

    m = datasets_subparsers.add_parser("mix", help="50%% of each of two datasets of one task, joined (the paper's mixed datasets)")
    m.add_argument("a", help="first dataset, e.g. hopper-3x1-medium")
    m.add_argument("b", help="second dataset, e.g. hopper-3x1-expert")
    m.add_argument("--out-dir", default=None, help="write here instead of the cache folder")
    m.add_argument("--quiet", action="store_true")
    m.set_defaults(func=run_mix)


def _expand(names: list[str], registry) -> list[str]:
    out = []
    for name in names:
        if name == "all":
            out += sorted(registry["datasets"])
        elif name == "all-lite":
            out += sorted(n for n, e in registry["datasets"].items() if e["size"] == "lite")
        else:
            out.append(name)
    return out


def run_build(args) -> int:
    from omiga.datasets import registry as reg

    registry = reg.load_registry()
    for name in _expand(args.names, registry):
        start = time.time()
        path = reg.build_dataset(name, force=args.force, verify=not args.no_verify, quiet=args.quiet, registry=registry,
                                 out_dir=Path(args.out_dir) if args.out_dir else None)
        entry = registry["datasets"].get(name, {})
        status = reg.build_verdict(path, entry.get("checksum")) if not args.no_verify else "built"
        print(f"{name}: {path} ({status}, {time.time() - start:.1f} s)")
    return 0


def run_list(args) -> int:
    from omiga.datasets import registry as reg

    registry = reg.load_registry()
    rows = []
    for name in reg.dataset_names(registry):
        e = registry["datasets"][name]
        if args.task and e["task"] != args.task.lower():
            continue
        r = e.get("returns", {})
        b = e.get("behaviour", {})
        cached = reg.dataset_path(name).exists()
        digits = reg.return_digits(e, registry)
        best, count = reg.best_behaviour_policy(e), len(e.get(reg.BEHAVIOUR_POLICIES) or ())
        policy = "-" if best is None else (f"{best['mean']:.{digits}f} ± {best['std']:.{digits}f}"
                                           + (f" (best of {count})" if count > 1 else ""))
        rows.append((name, f"{e.get('transitions', 0):,}", f"{e.get('episodes', 0):,}",
                     f"{r.get('mean', float('nan')):.{digits}f} ± {r.get('std', float('nan')):.{digits}f}",
                     f"{r.get('min', float('nan')):.{digits}f} / {r.get('max', float('nan')):.{digits}f}", policy,
                     f"{100 * e['win_rate']:.0f}%" if "win_rate" in e else "-",
                     str(e.get("target_return") or "-"), f"{b.get('trainer', '-')}", "yes" if cached else "no"))
    if not rows:
        print("no datasets in the registry" + (f" for task {args.task}" if args.task else ""))
        return 0
    header = ("dataset", "transitions", "episodes", "return mean ± std", "min / max", "policy, noise-free", "win rate",
              "target", "behaviour", "cached")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    for row in (header, *rows):
        print("  ".join(str(x).ljust(w) for x, w in zip(row, widths)))
    refs = registry.get("tasks", {})
    if refs:
        print()
        for task in sorted(refs):
            t = refs[task]
            if "expert_return" in t:
                print(f"{task}: normalisation references random {t['random_return']['mean']:.1f}, expert {t['expert_return']['mean']:.1f}")
            else:
                print(f"{task}: random-policy return {t['random_return']['mean']:.2f} (SMAC's 20-point scale, no normalised score)")
    print("\npolicy, noise-free: the return of the data's behaviour policy without its action noise (the best one "
          "where there are several), from the registry")
    print(f"\ncache: {reg.data_dir()}")
    return 0


def run_mix(args) -> int:
    from omiga.datasets import registry as reg

    registry = reg.load_registry()
    for name in (args.a, args.b):
        if name not in registry["datasets"]:
            raise OmigaInputError(name, f"unknown dataset (known: {', '.join(reg.dataset_names(registry))})")
    name = reg.mix_name(args.a, args.b, registry)
    path = reg.build_dataset(name, quiet=args.quiet, registry=registry, out_dir=Path(args.out_dir) if args.out_dir else None)
    print(f"{name}: {path}")
    return 0
