"""OMIGA training speed at the paper's sizes (a benchmark, not a test).

For each shape (Ant 2x4, Hopper 3x1, HalfCheetah 6x1) it measures, in the same run:

* omiga's update through the real training path — ``make_train_chunk`` (jit of a vmap over seeds of a
  lax.scan over updates, minibatches sampled on the device from a :class:`DeviceData`) on synthetic
  data of the right shapes, batch 128, hidden 256x2, mixer hidden 64 — for each ``--dtypes`` compute
  dtype and each ``--seeds-batch`` number of vmapped seeds;
* our PyTorch re-implementation of the paper authors' update (``benchmarks/torch_reference.py``), so
  the speed-up is a ratio of figures measured under the same machine load;
* the analytic matmul FLOPs of one update and the machine's measured matmul peak (float32 and bf16,
  PyTorch/oneDNN and XLA), hence the share of peak reached.

Measurements are interleaved in ``--rounds`` rounds (each config ``--seconds`` per round) so that load
changes hit every config alike; the best round is reported (load only ever slows a run down) with the
median alongside. Prints a table and writes ``--out`` (JSON, atomically).

``--against DIR`` and ``--against-xla-flags FLAGS`` measure every JAX configuration a second time in a worker
process, in the same rounds: with the omiga package of another checkout (e.g. a git worktree of the commit before
a change) and/or under other ``XLA_FLAGS`` (read once per process, so a flag can only differ between processes).

    python benchmarks/train_speed.py                       # all shapes, float32 + bfloat16, 1 and 5 seeds
    python benchmarks/train_speed.py --shapes ant --seconds 1 --rounds 2 --seeds-batch 1
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

if "--profile" in sys.argv[1:]:  # per-op timings need XLA:CPU's TraceMe annotations, enabled before jax starts
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

REPO = Path(__file__).resolve().parents[1]
# The checkout whose omiga package is measured: this one, or another in an --against worker (set by its parent).
CODE = Path(os.environ.get("OMIGA_BENCH_CODE") or REPO)
sys.path.insert(0, str(CODE))
sys.path.insert(0, str(REPO / "benchmarks"))

import jax  # noqa: E402
import jaxlib  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omiga.algos import ALGORITHMS, LearnerSpec, algorithm_entry, make_learner  # noqa: E402
from omiga.devices import cpu_model, has_bf16_matrix_units  # noqa: E402
from omiga.fileio import write_atomic  # noqa: E402
from omiga.train.loop import init_states, make_train_chunk, seed_keys  # noqa: E402
from omiga.train.sampler import DeviceData  # noqa: E402

# name -> (agents, per-agent input size (paper's global view incl. id), action size per agent)
SHAPES: dict[str, tuple[int, int, int]] = {"ant": (2, 113, 4), "hopper": (3, 14, 1), "halfcheetah": (6, 23, 1)}
LABELS = {"ant": "Ant 2x4", "hopper": "Hopper 3x1", "halfcheetah": "HalfCheetah 6x1"}
# The paper authors' PyTorch code on this machine (2 threads), and a float32 FLOP bound at ~250 GFLOP/s
# (docs/reference.md, "Training speed", with their sources).
PUBLISHED_TORCH = {"ant": 110.0, "hopper": 114.0, "halfcheetah": 68.0}
PUBLISHED_FP32_BOUND = {"ant": 490.0, "hopper": 425.0, "halfcheetah": 205.0}
BATCH, HIDDEN, MIXER_HIDDEN = 128, (256, 256), 64
DATA_ROWS = 10_000


# ------------------------------------------------------------------------------------------- FLOPs
def mlp_flops(rows: int, dims: list[int], backward: bool) -> int:
    """Matmul FLOPs (2 per multiply-add) of an MLP forward, plus its backward when ``backward``.

    The backward needs every weight gradient (as many FLOPs as the forward) and the activation gradient
    of every layer but the first (its input is data).
    """
    fwd = sum(2 * rows * a * b for a, b in zip(dims[:-1], dims[1:]))
    if not backward:
        return fwd
    return 3 * fwd - 2 * rows * dims[0] * dims[1]


def update_flops(num_agents: int, obs_dim: int, action_dim: int, batch: int = BATCH,
                 hidden: tuple[int, ...] = HIDDEN, mixer_hidden: int = MIXER_HIDDEN) -> dict[str, int]:
    """Matmul FLOPs of one OMIGA update (shared networks, one-hot id appended; state = obs_dim)."""
    n, rows, h = num_agents, batch * num_agents, list(hidden)
    q = [obs_dim + action_dim + n, *h, 1]
    v = [obs_dim + n, *h, 1]
    pi = [obs_dim + n, *h, 2 * action_dim]
    w = [obs_dim, mixer_hidden, n]
    b = [obs_dim, mixer_hidden, 1]
    parts = {
        "q_target_forward": mlp_flops(rows, q, False),
        "q_forward_backward": mlp_flops(rows, q, True),
        "v_target_forward_next": mlp_flops(rows, v, False),
        "v_forward_backward": mlp_flops(rows, v, True),
        "policy_forward_backward": mlp_flops(rows, pi, True),
        # target mixer: w(s) (its b(s) is unused), w(s') and b(s'); online mixer forward + backward.
        "mixer_target_forward": mlp_flops(batch, w, False) + mlp_flops(batch, w, False) + mlp_flops(batch, b, False),
        "mixer_forward_backward": mlp_flops(batch, w, True) + mlp_flops(batch, b, True),
    }
    parts["total"] = sum(parts.values())
    return parts


# ------------------------------------------------------------------------------------------ timing
def timed(run_once: Callable[[], int], seconds: float) -> tuple[float, float]:
    """Calls ``run_once`` (returns how many updates it ran, blocking) for ``seconds``; (updates/s, updates per
    CPU-second of this process, all its threads: on a machine shared with other work that figure varies less)."""
    done, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while True:
        done += run_once()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return done / elapsed, done / max(time.process_time() - cpu_start, 1e-9)


def synthetic_data(num_agents: int, obs_dim: int, action_dim: int, seed: int = 0) -> DeviceData:
    r = np.random.default_rng(seed)
    t, episodes = DATA_ROWS, 10
    lengths = np.full(episodes, t // episodes)
    next_index = np.arange(1, t + 1)
    next_index[np.cumsum(lengths) - 1] = t + np.arange(episodes)
    return DeviceData(
        state=jnp.asarray(r.normal(size=(t + episodes, obs_dim)), jnp.float32),
        obs=jnp.asarray(r.normal(size=(t + episodes, num_agents, obs_dim)), jnp.float32),
        avail=None,
        actions=jnp.asarray(np.tanh(r.normal(size=(t, num_agents, action_dim))), jnp.float32),
        reward=jnp.asarray(r.normal(size=t), jnp.float32),
        terminal=jnp.asarray(r.random(t) < 0.001, jnp.float32),
        next_index=jnp.asarray(next_index, jnp.int32),
        num_agents=num_agents, obs_mode="local", stored_mode="local")


class JaxConfig:
    """One training chunk of an algorithm (shape, dtype, vmapped seeds), compiled ahead of the measurement."""

    def __init__(self, shape: str, dtype: str, seeds: int, chunk: int, algo: str = "omiga"):
        n, o, a = SHAPES[shape]
        self.shape, self.dtype, self.seeds, self.chunk, self.algo = shape, dtype, seeds, chunk, algo
        self.data = synthetic_data(n, o, a)
        spec = LearnerSpec(num_agents=n, obs_dim=o, state_dim=o, action_sizes=(a,) * n, discrete=False)
        fields = {f.name for f in dataclasses.fields(algorithm_entry(algo).config)}
        sizes = {"compute_dtype": dtype, "hidden": HIDDEN, "mixer_hidden": MIXER_HIDDEN}
        learner = make_learner(algo, spec, **{k: v for k, v in sizes.items() if k in fields})
        init_keys, self.keys = seed_keys(list(range(seeds)))
        self.states = init_states(learner, init_keys)
        self.train_chunk = make_train_chunk(learner, BATCH, chunk)
        self.compiled = None
        self.compile_s = 0.0

    def compile(self) -> None:
        start = time.perf_counter()
        self.compiled = self.train_chunk.lower(self.states, self.keys, self.data).compile()
        self.compile_s = time.perf_counter() - start

    def xla_flops_per_update(self) -> float:
        """XLA's own count of the compiled chunk's floating-point operations, per update and seed.

        XLA counts a loop's body once, whatever its trip count: the scan's count is that of one update."""
        analysis = self.compiled.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list) else analysis
        return float(analysis.get("flops", 0.0)) / self.seeds

    def run_once(self) -> int:
        self.states, self.keys, metrics = self.compiled(self.states, self.keys, self.data)
        jax.block_until_ready(metrics)
        return self.chunk

    def warm(self) -> bool:
        self.states, self.keys, metrics = self.compiled(self.states, self.keys, self.data)
        return bool(all(np.isfinite(np.asarray(v)).all() for v in metrics.values()))


class Worker:
    """A subprocess answering one JSON line per JSON request line; its stderr is kept for the error message
    should it exit."""

    name = "worker"

    def __init__(self, command: list[str], env: dict[str, str] | None = None):
        self.stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr,
                                     text=True, cwd=REPO, env=env)

    def request(self, **req: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            self.stderr.seek(0)
            tail = "".join(self.stderr.readlines()[-5:])
            raise SystemExit(f"train_speed.py: error: the {self.name} exited:\n{tail}")
        return json.loads(line)

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)
        self.stderr.close()


class TorchWorker(Worker):
    """The PyTorch reference in a subprocess (``torch_reference.py --serve``), driven line by line.

    A separate process keeps torch's OpenMP runtime at its own (default) settings and keeps the two
    frameworks' thread pools from being resident in one process.
    """

    name = "torch reference worker"

    def __init__(self):
        super().__init__([sys.executable, str(REPO / "benchmarks" / "torch_reference.py"), "--serve"])


class AgainstWorker(Worker):
    """This script's JAX configurations in a subprocess (``--serve``), measured beside this process's in the same
    rounds: with another checkout's omiga (``code``) and/or other ``XLA_FLAGS`` (``xla_flags``; None keeps ours)."""

    name = "--against worker"

    def __init__(self, code: Path | None, xla_flags: str | None):
        env = dict(os.environ, OMIGA_BENCH_CODE=str(code or REPO))
        if xla_flags is not None:
            env["XLA_FLAGS"] = xla_flags
        super().__init__([sys.executable, str(Path(__file__).resolve()), "--serve"], env)


def serve() -> int:
    """``--serve``: the :class:`AgainstWorker`'s side. Requests: ``setup`` (configs as JaxConfig arguments, the
    compilation cache) compiles and warms them; ``run`` (index, seconds) times one and answers its it/s."""
    configs: list[JaxConfig] = []
    for line in sys.stdin:
        req = json.loads(line)
        if req["cmd"] == "setup":
            if req["cache_dir"]:
                jax.config.update("jax_compilation_cache_dir", req["cache_dir"])
                jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
            configs = [JaxConfig(*args) for args in req["configs"]]
            with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
                list(pool.map(lambda c: c.compile(), configs))
            answer = {"finite": [c.warm() for c in configs], "flops": [c.xla_flops_per_update() for c in configs],
                      "compile_s": [round(c.compile_s, 1) for c in configs], "git": git_commit(CODE),
                      "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS")}
        else:
            answer = dict(zip(("it_per_s", "it_per_cpu_s"), timed(configs[req["index"]].run_once, req["seconds"])))
        print(json.dumps(answer), flush=True)
    return 0


# -------------------------------------------------------------------------------------------- peak
def xla_matmul_gflops(n: int, dtype_name: str, seconds: float, reps: int = 8) -> float:
    dtype = jnp.dtype(dtype_name)
    xs = jax.random.normal(jax.random.PRNGKey(0), (reps, n, n)).astype(dtype)
    w = jax.random.normal(jax.random.PRNGKey(1), (n, n)).astype(dtype)

    @jax.jit
    def chain(xs, w):
        def body(acc, x):
            return acc + jnp.dot(x, w, preferred_element_type=jnp.float32), None
        return jax.lax.scan(body, jnp.zeros((n, n), jnp.float32), xs)[0]

    chain(xs, w).block_until_ready()
    best, end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        start = time.perf_counter()
        chain(xs, w).block_until_ready()
        best = max(best, reps * 2 * n**3 / (time.perf_counter() - start) / 1e9)
    return best


def measure_peaks(seconds: float, worker: TorchWorker | None) -> dict[str, Any]:
    peaks: dict[str, Any] = {"matmul_size": 1024}
    for dtype in ("float32", "bfloat16"):
        peaks[f"xla_{dtype}_gflops"] = round(xla_matmul_gflops(1024, dtype, seconds), 1)
        if worker is not None:
            peaks[f"torch_{dtype}_gflops"] = round(worker.request(cmd="peak", n=1024, dtype=dtype, seconds=seconds)["gflops"], 1)
    fp32 = [peaks[k] for k in ("torch_float32_gflops", "xla_float32_gflops") if k in peaks]
    bf16 = [peaks[k] for k in ("torch_bfloat16_gflops", "xla_bfloat16_gflops") if k in peaks]
    peaks["float32_peak_gflops"] = max(fp32)
    peaks["bfloat16_peak_gflops"] = max(bf16)
    return peaks



# ----------------------------------------------------------------------------------------- profile
def _op_category(name: str, instructions: dict[str, str], computations: dict[str, list[str]]) -> str:
    import re

    if name.startswith(("ynn_fusion", "dot", "onednn", "xnn")):
        return "matmul"
    if name.startswith("while"):
        return "rng loop (threefry)"
    line = instructions.get(name, "")
    called = re.search(r"calls=%(\S+?)[,\s]", line)
    body = "\n".join(computations.get(called.group(1), [])) if called else ""
    own = " ".join(re.findall(r'op_name="([^"]+)"', line))
    op_names = " ".join(re.findall(r'op_name="([^"]+)"', line + body))
    if "gather(" in body:
        return "minibatch gather (+ fused consumers)"
    if re.search(r"closed_call/(add|mul|div|sqrt|square|reduce_sum|pow|sub)\b", own) or "multiply_add" in name:
        return "optimiser + soft target updates"
    if "transpose(" in body or "MLP" in op_names or "Dense" in op_names:
        return "layer elementwise + weight transposes"
    return "losses, rng, bookkeeping"


def profile_breakdown(config: "JaxConfig", seconds: float) -> dict[str, Any]:
    """Per-op time of one compiled chunk from a jax.profiler trace, grouped into categories (thunks on
    both XLA threads; their sum exceeds wall time when two run at once)."""
    import collections
    import re

    from jax._src.lib import _profile_data

    hlo = config.compiled.as_text()
    computations: dict[str, list[str]] = {}
    current = None
    for line in hlo.split("\n"):
        m = re.match(r"^(ENTRY )?%(\S+) .*\{$", line)
        if m:
            current = m.group(2)
            computations[current] = []
        elif current and line.strip() == "}":
            current = None
        elif current:
            computations[current].append(line.strip())
    instructions = {}
    for lines in computations.values():
        for line in lines:
            m = re.match(r"(ROOT )?%(\S+) = ", line)
            if m:
                instructions[m.group(2)] = line
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        updates = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            updates += config.run_once()
        wall = time.perf_counter() - start
        jax.profiler.stop_trace()
        files = sorted(Path(trace_dir).rglob("*.xplane.pb"))
        data = _profile_data.ProfileData.from_file(str(files[-1]))
    total = collections.Counter()
    count = 0
    for plane in data.planes:
        for line in plane.lines:
            if "XLAEigen" not in line.name:
                continue
            for event in line.events:
                if event.name.startswith("ThunkExecutor"):
                    continue
                total[_op_category(event.name, instructions, computations)] += event.duration_ns
                count += 1
    op_time = sum(total.values())
    per_update = updates * config.seeds
    return {"updates": per_update, "wall_us_per_update": round(wall / per_update * 1e6, 1),
            "op_us_per_update": round(op_time / per_update / 1e3, 1),
            "thunks_per_update": round(count / per_update),
            "share_of_op_time": {k: round(v / op_time, 3) for k, v in total.most_common()}}

# ------------------------------------------------------------------------------------------ report
def git_commit(checkout: Path = REPO) -> dict[str, Any]:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=checkout, capture_output=True, text=True, check=False).stdout.strip()

    dirty = git("status", "--porcelain", "--untracked-files=no", "--", "omiga", "benchmarks/*.py")
    return {"commit": git("rev-parse", "HEAD"), "uncommitted_changes_in_package_or_benchmark_code": bool(dirty)}


def recorded_path(path: str | os.PathLike | None) -> str | None:
    """A folder as the results record it: relative to the checkout when inside it, ``~/...`` under the home
    folder, else its name alone, so that a committed record names no machine's absolute paths."""
    if not path:
        return None
    resolved = Path(path).expanduser().resolve()
    for root, prefix in ((REPO, ""), (Path.home().resolve(), "~/")):
        if resolved.is_relative_to(root):
            return prefix + resolved.relative_to(root).as_posix()
    return resolved.name


def summary(values: list[float]) -> dict[str, Any]:
    return {"best": round(max(values), 1), "median": round(statistics.median(values), 1),
            "rounds": [round(v, 1) for v in values]}


def ratios(ours: list[float], theirs: list[float]) -> dict[str, float]:
    """Ours over theirs: best over best, and the median of the rounds' ratios (each round measures the two back to
    back, so a change of load hits both)."""
    return {"best": round(max(ours) / max(theirs), 3),
            "median_of_rounds": round(statistics.median(a / b for a, b in zip(ours, theirs)), 3)}


def against_summary(ours: list[float], theirs: list[float], ours_cpu: list[float],
                    theirs_cpu: list[float]) -> dict[str, Any]:
    """The worker's it/s and it per CPU-second of one configuration, and ours over them (:func:`ratios`)."""
    return {"iterations_per_s": summary(theirs), "iterations_per_cpu_s": summary(theirs_cpu),
            "ratio": ratios(ours, theirs), "cpu_ratio": ratios(ours_cpu, theirs_cpu)}


def print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    peaks = result["peaks"]
    table = Table(title="OMIGA update speed: iterations/s, best of rounds; xA (B): A = ratio to the torch reference "
                        "measured in this run, B = ratio to the authors' published figure")
    table.add_column("shape")
    table.add_column("GFLOP/it", justify="right")
    table.add_column("torch ref (published)", justify="right")
    dtypes = result["args"]["dtypes"]
    seeds_batch = result["args"]["seeds_batch"]
    for dtype in dtypes:
        for s in seeds_batch:
            table.add_column(f"omiga {dtype}" + ("" if s == 1 else f" {s} seeds (seed-it/s)"), justify="right")
    for dtype in dtypes:
        table.add_column(f"{dtype} GFLOP/s (share of fp32 peak)", justify="right")
    for shape, r in result["shapes"].items():
        torch_best = r.get("torch_reference", {}).get("best")
        threads = r.get("torch_reference", {}).get("threads")
        row = [LABELS[shape], f"{r['flops_per_iteration']['total'] / 1e9:.3f}",
               (f"{torch_best:.0f} [{threads}t]" if torch_best else "-") + f" ({PUBLISHED_TORCH[shape]:.0f})"]
        for dtype in dtypes:
            for s in seeds_batch:
                m = r["omiga"][dtype][str(s)]
                ratio = (f" x{m['speedup_vs_torch']:.2f}" if "speedup_vs_torch" in m else "") + \
                    f" ({m['seed_iterations_per_s']['best'] / PUBLISHED_TORCH[shape]:.2f})"
                row.append(f"{m['seed_iterations_per_s']['best']:.0f}{ratio}")
        for dtype in dtypes:
            m = r["omiga"][dtype]["1"]
            row.append(f"{m['gflops']:.0f} ({100 * m['share_of_fp32_peak']:.0f}%)")
        table.add_row(*row)
    console = Console(width=200)
    console.print(table)
    load = result["machine"]["load_average_1min"]
    console.print(f"fp32 matmul peak {peaks['float32_peak_gflops']:.0f} GFLOP/s, bf16 {peaks['bfloat16_peak_gflops']:.0f} "
                  f"(xla fp32 {peaks['xla_float32_gflops']:.0f}, xla bf16 {peaks['xla_bfloat16_gflops']:.0f}"
                  + (f", torch fp32 {peaks['torch_float32_gflops']:.0f}, torch bf16 {peaks['torch_bfloat16_gflops']:.0f}" if "torch_float32_gflops" in peaks else "")
                  + f"); 1-min load average during the run {load['min']:.1f}-{load['max']:.1f} on {result['machine']['cpus']} CPUs")


def main(argv: list[str] | None = None) -> int:
    if (sys.argv[1:] if argv is None else argv) == ["--serve"]:
        return serve()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shapes", default="ant,hopper,halfcheetah", help="comma list of " + ",".join(SHAPES))
    parser.add_argument("--dtypes", default="float32,bfloat16", help="omiga compute dtypes")
    parser.add_argument("--seeds-batch", default="1,5", help="numbers of seeds vmapped in one chunk")
    parser.add_argument("--seconds", type=float, default=1.5, help="seconds per measurement (per config and round)")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds of measurements")
    parser.add_argument("--chunk", type=int, default=100, help="updates per compiled call (lax.scan length)")
    parser.add_argument("--peak-seconds", type=float, default=1.0, help="seconds per matmul peak measurement")
    parser.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    parser.add_argument("--algos", default=",".join(a for a in ALGORITHMS if a != "omiga"),
                        help="other algorithms measured beside omiga (float32, 1 seed; '' for none)")
    parser.add_argument("--profile", action="store_true",
                        help="after the timings, profile each 1-seed chunk and record where its op time goes")
    parser.add_argument("--torch-threads", default=None,
                        help="comma list of torch thread counts to measure (the best is the reference); "
                             "default: the number of CPUs and 1")
    parser.add_argument("--cache-dir", default=str(REPO / ".cache" / "jax"),
                        help="persistent XLA compilation cache (default .cache/jax in the checkout; '' to disable); "
                             "saves the compile time of reruns")
    parser.add_argument("--against", type=Path, default=None, metavar="DIR",
                        help="also measure every JAX configuration with the omiga package of checkout DIR (e.g. a git "
                             "worktree of an earlier commit), in a worker process, in the same rounds")
    parser.add_argument("--against-xla-flags", default=None, metavar="FLAGS",
                        help="the worker's XLA_FLAGS ('' for none; default: this process's); alone, it compares "
                             "this checkout under two sets of flags")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "train_speed.json")
    args = parser.parse_args(argv)
    shapes = [s for s in args.shapes.split(",") if s]
    dtypes = [d for d in args.dtypes.split(",") if d]
    seeds_batch = [int(s) for s in args.seeds_batch.split(",") if s]
    unknown = [s for s in shapes if s not in SHAPES]
    if unknown:
        parser.error(f"unknown shapes {unknown} (known: {', '.join(SHAPES)})")
    if args.against is not None and not (args.against / "omiga" / "__init__.py").is_file():
        parser.error(f"--against {args.against}: not a checkout of omiga (no omiga/__init__.py there)")
    against = args.against is not None or args.against_xla_flags is not None
    with_torch = not args.no_torch
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    worker = TorchWorker() if with_torch else None
    if worker is not None:
        info = worker.request(cmd="info")
        torch_version = info["torch"]
        thread_counts = ([int(t) for t in args.torch_threads.split(",")] if args.torch_threads
                         else sorted({info["default_threads"], 1}, reverse=True))
    loads: list[float] = [os.getloadavg()[0]]
    started = time.time()

    print("compiling training chunks ...", flush=True)
    jax_configs = {(s, d, n): JaxConfig(s, d, n, args.chunk) for s in shapes for d in dtypes for n in seeds_batch}
    algos = [a for a in args.algos.split(",") if a]
    # Every algorithm and omiga itself at float32, 1 seed, with XLA's FLOP count: like for like. OMIGA's row is its
    # float32 1-seed configuration above where the run has one (measured once, recorded under both keys).
    aliases = {(s, "omiga"): (s, "float32", 1) for s in shapes if (s, "float32", 1) in jax_configs}
    for a in ["omiga"] + algos:
        jax_configs.update({(s, a): JaxConfig(s, "float32", 1, args.chunk, algo=a) for s in shapes if (s, a) not in aliases})
    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        list(pool.map(lambda c: c.compile(), jax_configs.values()))
    finite = {"/".join(map(str, key)): c.warm() for key, c in jax_configs.items()}
    keys = list(jax_configs)
    against_worker = AgainstWorker(args.against, args.against_xla_flags) if against else None
    if against_worker is not None:  # compiled after ours: one CPU-heavy process at a time
        configs = [[c.shape, c.dtype, c.seeds, c.chunk, c.algo] for c in jax_configs.values()]
        against_setup = against_worker.request(cmd="setup", configs=configs, cache_dir=args.cache_dir)
        against_flops = dict(zip(keys, against_setup["flops"]))
        finite.update({"against/" + "/".join(map(str, key)): ok for key, ok in zip(keys, against_setup["finite"])})
    jax_configs.update({alias: jax_configs[key] for alias, key in aliases.items()})
    if with_torch:
        for s in shapes:
            for t in thread_counts:
                finite[f"{s}/torch/{t}threads"] = worker.request(cmd="run", shape=list(SHAPES[s]), threads=t,
                                                                 seconds=0.2, warmup=10)["finite"]
    compile_done = time.time()

    print("measuring matmul peaks ...", flush=True)
    peaks = measure_peaks(args.peak_seconds, worker)
    loads.append(os.getloadavg()[0])

    timings: dict[tuple, list[float]] = {}   # it/s per round (torch and JAX configurations)
    cpu_timings: dict[tuple, list[float]] = {}   # it per CPU-second per round (JAX configurations)
    against_timings: dict[tuple, list[float]] = {}
    against_cpu_timings: dict[tuple, list[float]] = {}

    def measure(key: tuple, rnd: int) -> None:
        """One round of a JAX configuration, and of the worker's right before or after it (alternately)."""
        def ours() -> None:
            rate, cpu_rate = timed(jax_configs[key].run_once, args.seconds)
            timings.setdefault(key, []).append(rate)
            cpu_timings.setdefault(key, []).append(cpu_rate)

        def theirs() -> None:
            answer = against_worker.request(cmd="run", index=keys.index(key), seconds=args.seconds)
            against_timings.setdefault(key, []).append(answer["it_per_s"])
            against_cpu_timings.setdefault(key, []).append(answer["it_per_cpu_s"])

        for run in ([ours] if against_worker is None else [ours, theirs] if rnd % 2 == 0 else [theirs, ours]):
            run()
            loads.append(os.getloadavg()[0])

    for rnd in range(args.rounds):
        print(f"round {rnd + 1}/{args.rounds} ...", flush=True)
        for s in shapes:
            if with_torch:
                for t in thread_counts:
                    answer = worker.request(cmd="run", shape=list(SHAPES[s]), threads=t, seconds=args.seconds)
                    timings.setdefault((s, "torch", t), []).append(answer["it_per_s"])
                    loads.append(os.getloadavg()[0])
            for d in dtypes:
                for n in seeds_batch:
                    measure((s, d, n), rnd)
            for a in ["omiga"] + algos:
                if (s, a) not in aliases:
                    measure((s, a), rnd)
    for alias, key in aliases.items():
        timings[alias], cpu_timings[alias] = timings[key], cpu_timings[key]
        if against_worker is not None:
            against_timings[alias], against_flops[alias] = against_timings[key], against_flops[key]
            against_cpu_timings[alias] = against_cpu_timings[key]

    shape_results: dict[str, Any] = {}
    for s in shapes:
        n_agents, o, a = SHAPES[s]
        flops = update_flops(n_agents, o, a)
        r: dict[str, Any] = {"agents": n_agents, "obs_dim": o, "action_dim": a, "batch": BATCH,
                             "hidden": list(HIDDEN), "mixer_hidden": MIXER_HIDDEN, "flops_per_iteration": flops,
                             "published_authors_torch_it_per_s": PUBLISHED_TORCH[s],
                             "published_fp32_bound_it_per_s": PUBLISHED_FP32_BOUND[s],
                             "measured_fp32_bound_it_per_s": round(peaks["float32_peak_gflops"] * 1e9 / flops["total"], 1),
                             "omiga": {}}
        torch_best = None
        if with_torch:
            per_threads = {t: summary(timings[(s, "torch", t)]) for t in thread_counts}
            best_threads = max(thread_counts, key=lambda t: per_threads[t]["best"])
            r["torch_reference"] = dict(per_threads[best_threads], threads=best_threads,
                                        by_threads={str(t): v for t, v in per_threads.items()})
            torch_best = r["torch_reference"]["best"]
            r["torch_reference"]["gflops"] = round(torch_best * flops["total"] / 1e9, 1)
            r["torch_reference"]["share_of_fp32_peak"] = round(torch_best * flops["total"] / 1e9 / peaks["float32_peak_gflops"], 3)
        for d in dtypes:
            r["omiga"][d] = {}
            for n in seeds_batch:
                # timings are updates/s summed over the vmapped seeds (each chunk runs chunk updates per seed).
                total = [v * n for v in timings[(s, d, n)]]
                m: dict[str, Any] = {"seeds": n, "compile_s": round(jax_configs[(s, d, n)].compile_s, 1),
                                     "seed_iterations_per_s": summary(total),
                                     "iterations_per_s_per_seed": summary([v / n for v in total]),
                                     "seed_iterations_per_cpu_s": summary([v * n for v in cpu_timings[(s, d, n)]])}
                best = m["seed_iterations_per_s"]["best"]
                m["gflops"] = round(best * flops["total"] / 1e9, 1)
                m["share_of_fp32_peak"] = round(m["gflops"] / peaks["float32_peak_gflops"], 3)
                m["share_of_bf16_peak"] = round(m["gflops"] / peaks["bfloat16_peak_gflops"], 3)
                if torch_best:
                    m["speedup_vs_torch"] = round(best / torch_best, 2)
                    m["speedup_vs_published_torch"] = round(best / PUBLISHED_TORCH[s], 2)
                if against_worker is not None:
                    m["against"] = against_summary(total, [v * n for v in against_timings[(s, d, n)]],
                                                   [v * n for v in cpu_timings[(s, d, n)]],
                                                   [v * n for v in against_cpu_timings[(s, d, n)]])
                r["omiga"][d][str(n)] = m
        # Other algorithms next to omiga, both float32 / 1 seed / XLA-counted FLOPs, measured in the same rounds.
        reference = summary(timings[(s, "omiga")])["best"]
        reference_flops = jax_configs[(s, "omiga")].xla_flops_per_update()
        r["algorithms"] = {}
        for a in ["omiga"] + algos:
            speed, flops_a = summary(timings[(s, a)]), jax_configs[(s, a)].xla_flops_per_update()
            r["algorithms"][a] = {"iterations_per_s": speed, "iterations_per_cpu_s": summary(cpu_timings[(s, a)]),
                                  "xla_flops_per_update": flops_a,
                                  "compile_s": round(jax_configs[(s, a)].compile_s, 1),
                                  "speed_vs_omiga": round(speed["best"] / reference, 2),
                                  "flops_vs_omiga": round(flops_a / reference_flops, 2)}
            if against_worker is not None:
                r["algorithms"][a]["against"] = dict(against_summary(timings[(s, a)], against_timings[(s, a)],
                                                                     cpu_timings[(s, a)], against_cpu_timings[(s, a)]),
                                                     xla_flops_per_update=against_flops[(s, a)])
        shape_results[s] = r

    result = {
        "benchmark": "omiga train_speed",
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "args": {"shapes": shapes, "dtypes": dtypes, "seeds_batch": seeds_batch, "algos": algos, "seconds": args.seconds,
                 "rounds": args.rounds, "chunk": args.chunk, "batch": BATCH, "torch": with_torch},
        "git": git_commit(),
        "versions": {"python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__, "torch": torch_version if with_torch else None,
                     "numpy": np.__version__},
        "machine": {"cpu": cpu_model(), "bf16_matrix_units": has_bf16_matrix_units(), "cpus": os.cpu_count(), "jax_devices": [str(d) for d in jax.devices()],
                    "torch_threads_measured": thread_counts if with_torch else None,
                    "compile_cache": recorded_path(args.cache_dir),
                    "env": {k: os.environ.get(k) for k in ("XLA_FLAGS", "OMP_WAIT_POLICY", "OMP_NUM_THREADS")},
                    "torch_omp_wait_policy": (info["omp_wait_policy"] or "default (active)") if with_torch else None,
                    "load_average_1min": {"min": min(loads), "max": max(loads),
                                          "mean": round(statistics.mean(loads), 2), "samples": len(loads)}},
        "peaks": peaks,
        "all_outputs_finite": finite,
        "wall_s": {"compile_and_warmup": round(compile_done - started, 1), "total": round(time.time() - started, 1)},
        "shapes": shape_results,
        "notes": ("it/s = gradient updates per second; for k vmapped seeds seed_iterations_per_s counts the updates "
                  "of all seeds. best = fastest round (machine load only slows runs down); ratios use best vs best "
                  "of the same run. share_of_fp32_peak = analytic matmul FLOPs x it/s / the measured float32 "
                  "matmul peak (max of torch and XLA at 1024^3). torch_reference is our re-implementation of the "
                  "authors' update (benchmarks/torch_reference.py), measured with each thread count in "
                  "torch_threads_measured (the best is used); published_authors_torch_it_per_s is the "
                  "authors' own code, measured earlier on this machine (docs/reference.md)."),
    }
    if against_worker is not None:
        # what the worker measured: ratios in each configuration's "against" are ours over the worker's
        result["against"] = {"code": recorded_path(args.against) if args.against is not None else "this checkout",
                             "git": against_setup["git"], "jax": against_setup["jax"],
                             "xla_flags": against_setup["xla_flags"]}
        against_worker.close()
    if worker is not None:
        worker.close()
    if args.profile:
        print("profiling ...", flush=True)
        for s in shapes:
            for d in dtypes:
                config = jax_configs.get((s, d, 1))
                if config is not None:
                    result["shapes"][s]["omiga"][d]["1"]["profile"] = profile_breakdown(config, args.seconds)
    write_atomic(args.out, (json.dumps(result, indent=2) + "\n").encode())
    print_table(result)
    if against_worker is not None:
        print(f"against {result['against']['code']} (XLA_FLAGS={result['against']['xla_flags']!r}): our it/s over its "
              "(best / median of rounds); per CPU-second, median of rounds")
        for s, r in result["shapes"].items():
            cells = [f"{a} {m['against']['ratio']['best']:.2f} / {m['against']['ratio']['median_of_rounds']:.2f}; "
                     f"{m['against']['cpu_ratio']['median_of_rounds']:.2f}" for a, m in r["algorithms"].items()]
            print(f"  {LABELS[s]}: " + ", ".join(cells))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
