"""Run a suite: every cell trained (seeds as a batch dimension), evaluated and recorded, resumably.

Each cell trains through the public API (:func:`omiga.train.train`) in its own run folder,
``<runs>/<dataset>/<algo>[+overrides]/<steps>x<seeds>-<digest>/`` (:attr:`~omiga.bench.suites.Cell.run_key`;
suites that train the same cell share it and train it once), checkpointing every ``protocol.checkpoint_every``
steps. When it finishes, the driver writes one record per seed (:mod:`omiga.bench.records`), atomically. Re-running a
sweep skips the cells whose records are complete, finishes cells whose training ended but whose records
were not written, and resumes the others from their checkpoints; a ``kill -9`` at any moment loses at most
one checkpoint interval per running cell and never leaves half a record.

Backends:

- ``local`` (default): cells one after another in this process, or ``workers`` processes at a time, each
  bound to its own slice of the CPUs and ending with the sweep, however the sweep ends;
- ``ray``: every cell is a Ray task (``num_cpus=cpus_per_run``) on the cluster at ``address`` (Ray's own
  address syntax: ``auto``, ``ray://head:10001``...; none starts a local instance). Every node needs omiga
  and the datasets; run folders live on the node that trains the cell (a shared file system lets any
  node resume any cell), records are written by the driver.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import ctypes
import datetime
import fcntl
import functools
import json
import multiprocessing
import os
import signal
import socket
import statistics
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from omiga.bench.records import (DEVICES_SEPARATOR, code_version, dataset_rebuilt, read_record, record_path, trained_algo_config,
                                 write_record)
from omiga.bench.suites import Cell, Suite
from omiga.errors import OmigaInputError
from omiga.fileio import write_all, write_atomic, writing
from omiga.progress import progress_bar

Backend = Literal["local", "ray"]
BACKENDS = ("local", "ray")
WALL_FILE = "bench_calls.json"
"""Per run folder: every call, ``{"seconds", "commit", "device"}`` (commit and device null for a call that only
read the finished run back), so a resumed or shared cell's record counts all the wall time and names the code
and machines that trained it. ``seconds`` is rewritten every :data:`WALL_BEAT_SECONDS` while the call runs, so a
call killed midway still counts up to its last beat (files from before the beat have null for a killed call)."""
WALL_BEAT_SECONDS = 30.0
LOCK_FILE = "bench.lock"
"""Per run folder: locked (``flock``) while a call trains in it, naming its holder (``{"pid", "host", "since"}``)."""
PARENT_POLL_SECONDS = 1.0
"""How often a pool worker checks that its sweep is still there (where the kernel cannot tell it, see _die_with)."""


@dataclass
class SweepResult:
    """What one call of :func:`run_sweep` did."""

    cells: int
    skipped: int = 0
    copied: dict[str, str] = field(default_factory=dict)
    """Cells whose records were copied from another suite that recorded the same training (:func:`shared_records`),
    each with that suite's name."""
    finished: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def run_dir_of(runs_dir: str | Path, cell: Cell) -> Path:
    """The cell's run folder, shared by the suites that train the same cell (:attr:`Cell.run_key`)."""
    return Path(runs_dir) / cell.run_key


def is_recorded(records_dir: str | Path, suite: str, protocol: str, cell: Cell) -> bool:
    """Whether every seed of ``cell`` has a record of the protocol's final step, trained with the config the cell
    trains now (a stale record, e.g. from before a paper setting applied, is trained again and replaced)."""
    return _recorded_state(records_dir, suite, protocol, cell) == "done"


def _recorded_state(records_dir: str | Path, suite: str, protocol: str, cell: Cell) -> str:
    """"done", "missing" (a seed has no complete record) or "stale: <the config differences>"."""
    differences: set[str] = set()
    for seed in cell.protocol.seeds:
        path = record_path(records_dir, suite, protocol, cell.slug, seed)
        if not path.exists():
            return "missing"
        try:
            record = read_record(path)
        except OmigaInputError:
            return "missing"
        if record["final"]["step"] != cell.protocol.steps:
            return "missing"
        differences.update(cell.config_differences(*trained_algo_config(record)))
        if rebuilt := dataset_rebuilt(record):
            differences.add(rebuilt)
    return f"stale: recorded with {', '.join(sorted(differences))}" if differences else "done"


def shared_records(records_dir: str | Path, suite: str, protocol: str,
                   cell: Cell) -> tuple[str, list[dict[str, Any]]] | None:
    """Another suite's current records of the same training (its run folder, :attr:`Cell.run_key`, which covers
    the config, dataset and protocol): that suite's name and the records relabelled as ``suite``'s, or None
    unless one suite has a record for every seed of ``cell``.

    So a cell that suites share trains once even after its run folder was deleted (the records kept, the
    checkpoints and logs not)."""
    found: dict[str, dict[int, dict[str, Any]]] = {}
    for path in sorted(Path(records_dir).glob(f"*/*/{cell.slug.split('/')[0]}/*/seed*.json")):
        source = path.relative_to(records_dir).parts[0]
        if source == suite:
            continue
        try:
            record = read_record(path)
        except OmigaInputError:
            continue
        if (record.get("train_config", {}).get("out_dir") == cell.run_key and record["seed"] in cell.protocol.seeds
                and record["final"]["step"] == cell.protocol.steps
                and not cell.config_differences(*trained_algo_config(record)) and not dataset_rebuilt(record)):
            found.setdefault(source, {})[record["seed"]] = record
    for source, by_seed in found.items():
        if set(by_seed) == set(cell.protocol.seeds):
            return source, [{**by_seed[seed], "suite": suite, "protocol": protocol, "cell": cell.slug,
                             "label": cell.label, "overrides": dict(cell.overrides)} for seed in cell.protocol.seeds]
    return None


def cell_state(runs_dir: str | Path, records_dir: str | Path, suite: str, protocol: str, cell: Cell) -> str:
    """What a sweep would do with ``cell``, in words: "done", "trained, to be recorded" (e.g. by another suite
    that shares its run folder), "recorded by suite S, to be copied" (the same training, its run folder gone:
    :func:`shared_records`), "partly trained: step N of M" (it resumes from its checkpoint's step) or "new", the
    last four with the stale records they will replace."""
    recorded = _recorded_state(records_dir, suite, protocol, cell)
    if recorded == "done":
        return "done"
    stale = f" ({recorded}: trains again)" if recorded.startswith("stale") else ""
    folder = run_dir_of(runs_dir, cell)
    if _finished(folder, cell.protocol.steps):
        return "trained, to be recorded" + stale
    shared = shared_records(records_dir, suite, protocol, cell)
    if shared is not None:
        return f"recorded by suite {shared[0]}, to be copied" + (f" ({recorded}: replaced)" if stale else "")
    from omiga.train.checkpoint import read_checkpoint
    from omiga.train.fit import CHECKPOINT_NAME

    checkpoint = folder / CHECKPOINT_NAME
    if not checkpoint.exists():
        return "new" + stale
    try:
        step = f"step {read_checkpoint(checkpoint)['step']:,} of {cell.protocol.steps:,}"
    except OmigaInputError as error:
        step = str(error)
    return f"partly trained: {step}{stale}"


def _finished(run_dir: Path, steps: int) -> bool:
    """Whether the run folder's training reached ``steps`` and its final evaluation."""
    summary = _results(run_dir)
    return summary is not None and summary.get("step") == steps and "final" in summary


# ------------------------------------------------------------------------------ one cell, anywhere
def _results(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / "results.json"
    return json.loads(path.read_text()) if path.exists() else None


def _logged_rates(run_dir: Path) -> list[tuple[int, float]]:
    """(step, steps/s) of each row of ``metrics.csv``, by step (it survives resumes: rows past a checkpoint are
    dropped and logged again; the seeds of a batch share one row rate)."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("steps_per_second")]
    return sorted({int(r["step"]): float(r["steps_per_second"]) for r in rows}.items())


def _train_seconds(rates: list[tuple[int, float]]) -> float:
    """Training time of the whole run from its :func:`_logged_rates`: each row's steps since the previous row over
    its steps/s."""
    seconds, previous = 0.0, 0
    for step, rate in rates:
        seconds += (step - previous) / rate if rate > 0 else 0.0
        previous = step
    return seconds


def _typical_rate(rates: list[tuple[int, float]]) -> float | None:
    """The run's it/s: the median of its :func:`_logged_rates`, so that a stretch where the process was suspended
    (SIGSTOP, a laptop asleep) or the machine briefly overloaded does not stand for the whole run, as it would
    in steps / train_seconds."""
    positive = [rate for _, rate in rates if rate > 0]
    return round(statistics.median(positive), 2) if positive else None


def _device() -> str:
    """Where this process trains, as far as it/s depends on it: the JAX device, the CPU model and whether it
    multiplies bf16 natively (float32 it/s differ about 2x between this project's machines, and bfloat16 is
    emulated, and slower than float32, without matrix units), and the cores XLA may use."""
    import jax

    from omiga.devices import cpu_model, has_bf16_matrix_units

    device = jax.devices()[0]
    total = os.cpu_count()
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else total
    units = "bf16 matrix units" if has_bf16_matrix_units() else "no bf16 matrix units"
    # XLA's CPU thread pool follows the affinity (see core_slices), so it/s depends on the usable cores
    return f"{device.platform} ({device.device_kind}, {cpu_model()}, {units}, {usable} of {total} CPU cores)"


def _devices_of(calls: list[dict[str, Any]]) -> str:
    """The devices a cell trained on, in the order of its calls (a run resumed on another machine names
    both); a folder whose calls predate the per-call device is taken to have trained here."""
    found = list(dict.fromkeys(c["device"] for c in calls if c.get("device")))
    return DEVICES_SEPARATOR.join(found) if found else _device()


def _dataset_identity(dataset: str, metadata: dict[str, Any]) -> tuple[str, str]:
    """(task, quality) of a registry dataset; a file is ``<scenario>-<agent_conf>`` of quality ``custom``."""
    from omiga.datasets.registry import load_registry

    entry = load_registry()["datasets"].get(dataset)
    if entry is not None:
        return entry["task"], entry["quality"]
    task = metadata["scenario"] + (f"-{metadata['agent_conf']}" if metadata.get("agent_conf") else "")
    return task, "custom"


def cell_records(suite: str, protocol: str, cell: Cell, run_dir: Path, calls: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One record per seed of a finished run folder; ``calls`` are the folder's completed calls (:data:`WALL_FILE`)."""
    from omiga.train.fit import compute_dtype_segments

    if not _finished(run_dir, cell.protocol.steps):
        raise OmigaInputError(run_dir, "run has not finished: no final evaluation in results.json")
    summary = _results(run_dir)
    run = summary["run"]
    metadata = run["dataset_metadata"]
    task, quality = _dataset_identity(cell.dataset, metadata)
    rates = _logged_rates(run_dir)
    train_seconds = _train_seconds(rates)
    common = {
        "suite": suite, "protocol": protocol, "cell": cell.slug, "label": cell.label, "algo": cell.algo,
        "overrides": dict(cell.overrides), "algo_config": run["algo_config"],
        "compute_dtypes": compute_dtype_segments(run),
        # the run folder relative to --runs, not the absolute path it had on the machine that trained it
        "train_config": {**run["train"], "out_dir": cell.run_key},
        "dataset": cell.dataset, "task": task, "quality": quality, "env": metadata["env"],
        "dataset_checksum": run["dataset_checksum"], "behaviour_return": run["behaviour_return"],
        "behaviour_win_rate": run.get("behaviour_win_rate"), "seeds_in_batch": list(cell.protocol.seeds),
        "iterations_per_s": _typical_rate(rates),
        "train_seconds": round(train_seconds, 1), "wall_seconds": round(sum(c["seconds"] or 0.0 for c in calls), 1),
        # the code of the last call that trained (a shared cell may be recorded by a later one)
        "commit": next((c["commit"] for c in reversed(calls) if c["commit"]), code_version()), "device": _devices_of(calls),
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}

    def evaluation(entry: dict[str, Any], i: int) -> dict[str, Any]:
        return {"step": entry["step"], "return_mean": entry["return_mean"][i], "return_std": entry["return_std"][i],
                "normalised_score": entry["normalised_score"][i] if "normalised_score" in entry else None,
                "win_rate": entry["win_rate"][i] if "win_rate" in entry else None}

    checks = _value_checks(cell, run, run_dir)
    return [{**common, "seed": seed, "evaluations": [evaluation(e, i) for e in summary["history"]],
             "final": evaluation(summary["final"], i), "value_check": checks.get(seed)}
            for i, seed in enumerate(cell.protocol.seeds)]


def _value_checks(cell: Cell, run: dict[str, Any], run_dir: Path) -> dict[int, dict[str, Any]]:
    """Per seed, whether the cell's critic diverged (:func:`omiga.train.health.value_checks`); empty where the
    algorithm logs no return estimate (BC) or the run predates ``reward_range`` in its description."""
    from omiga.algos import algorithm_entry
    from omiga.train.health import checked_bounds, value_checks

    metrics = algorithm_entry(cell.algo).learner.return_estimates
    bounds = checked_bounds(metrics, run["algo_config"].get("gamma"), run.get("reward_range"))
    if bounds is None or not (run_dir / "metrics.csv").exists():
        return {}
    return value_checks(run_dir / "metrics.csv", cell.protocol.seeds, metrics, bounds)


def train_cell(suite: str, protocol: str, cell: Cell, run_dir: str) -> list[dict[str, Any]]:
    """Train (or resume, or just read back) one cell in ``run_dir``; returns its per-seed records.

    A top-level function of picklable arguments, so a process pool and Ray can run it as it is.
    """
    from omiga.train import TrainConfig, train
    from omiga.train.fit import CHECKPOINT_NAME

    folder = Path(run_dir)
    p = cell.protocol
    with _exclusive(folder):
        trains = not _finished(folder, p.steps)
        calls = json.loads((folder / WALL_FILE).read_text()) if (folder / WALL_FILE).exists() else []
        # the machine is named before training, so a call killed midway still says where it trained
        this_call = {"commit": code_version(), "device": _device()} if trains else {"commit": None, "device": None}
        with _timed_call(folder / WALL_FILE, calls, this_call):
            if trains:
                config = TrainConfig(steps=p.steps, seeds=p.seeds, eval_every=p.eval_every, eval_episodes=p.eval_episodes,
                                     checkpoint_every=p.checkpoint_every, log_every=min(1000, p.checkpoint_every),
                                     out_dir=str(folder), progress=False)
                train(cell.dataset, cell.algo, config, resume=(folder / CHECKPOINT_NAME).exists(), **dict(cell.overrides))
        return cell_records(suite, protocol, cell, folder, calls)


@contextlib.contextmanager
def _timed_call(path: Path, calls: list[dict[str, Any]], call: dict[str, Any],
                beat: float = WALL_BEAT_SECONDS) -> Iterator[None]:
    """Append ``call`` to ``calls`` and keep its ``seconds`` current in ``path`` while the body runs: written
    at the start, every ``beat`` seconds from a background thread, and exactly at the end."""
    start = time.perf_counter()
    calls.append({"seconds": 0.0, **call})
    stop = threading.Event()

    def write() -> None:   # never concurrent: the beat thread starts after the first write and is joined before the last
        calls[-1]["seconds"] = round(time.perf_counter() - start, 2)
        write_atomic(path, json.dumps(calls).encode())

    def beat_until_stopped() -> None:
        while not stop.wait(beat):
            write()

    write()
    beater = threading.Thread(target=beat_until_stopped, name="omiga-wall-beat", daemon=True)
    beater.start()
    try:
        yield
    finally:
        stop.set()
        beater.join()
        write()


@contextlib.contextmanager
def _exclusive(folder: Path) -> Iterator[None]:
    """Hold ``folder``'s lock while a cell trains in it: two sweeps that share a cell (another suite, another
    terminal) never train it at once. The lock is the kernel's (``flock`` on the open file), so it goes with the
    process that holds it however that process ends, a ``kill -9`` included: a lock whose holder is gone is free
    to take, and a pid reused since cannot hold it. The file names its holder, so a refused sweep can say who
    trains the cell."""
    path = folder / LOCK_FILE
    with writing(path):
        folder.mkdir(parents=True, exist_ok=True)
        handle = open(path, "a+b", buffering=0)   # unbuffered: a failed write leaves nothing for close() to retry
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OmigaInputError(folder, f"another sweep is training this cell now ({_lock_holder(path)}); "
                                          "run again when it has finished") from None
        except OSError as error:   # e.g. ENOLCK or ENOSYS: a network file system without locks
            raise OmigaInputError(path, f"cannot be locked ({error.strerror}): put --runs on a file system with "
                                        "file locks") from None
        # written in place: a new file (write_atomic) would be another inode, which another sweep could lock
        with writing(path):
            handle.seek(0)
            handle.truncate()
            holder = {"pid": os.getpid(), "host": socket.gethostname(),
                      "since": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
            write_all(handle, json.dumps(holder).encode())
        yield


def _lock_holder(path: Path) -> str:
    """Who holds the lock at ``path``, in words, as its holder wrote it."""
    try:
        holder = json.loads(path.read_text())
        return f"pid {holder['pid']} on {holder['host']} since {holder['since']}"
    except (OSError, ValueError, TypeError, KeyError):   # held by a holder still writing its name, or an older omiga
        return "its holder is not named in " + str(path)


# ------------------------------------------------------------------------------------- progress
def _last_step(run_dir: Path) -> int:
    """The last step logged in a run folder's metrics.csv (0 when none), read from the file's tail."""
    path = run_dir / "metrics.csv"
    try:
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - 4096))
            lines = f.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return 0
    for line in reversed(lines[1:] if len(lines) > 1 else []):
        head = line.split(",", 1)[0]
        if head.isdigit():
            return int(head)
    return 0


class SweepProgress:
    """One display for the whole sweep: seed-steps trained, cells done / running / left, estimated time.

    A background thread reads the running cells' ``metrics.csv`` every ``interval`` seconds, so it works
    the same for cells trained in this process, in worker processes, or on Ray nodes sharing the disk.
    """

    def __init__(self, cells: list[Cell], done: int, run_dirs: dict[str, Path], enabled: bool, interval: float = 2.0):
        self.cells = {c.slug: c for c in cells}
        self.run_dirs = run_dirs
        self.done, self.total = done, len(cells) + done
        self.running: set[str] = set()
        self.finished_steps = 0
        # seed-steps that a killed sweep trained in the cells it left unfinished: the bar starts past them, and its
        # rate and time left count only the work of this call
        self.prior = {c.slug: _last_step(run_dirs[c.slug]) * len(c.protocol.seeds) for c in cells}
        total_steps = sum(c.protocol.steps * len(c.protocol.seeds) for c in cells)
        self.bar = progress_bar(total_steps, desc="sweep", unit="seed-step", initial=sum(self.prior.values()),
                                disable=not enabled, dynamic_ncols=True)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, args=(interval,), daemon=True)
        self._thread.start()

    def start(self, slug: str) -> None:
        with self._lock:
            self.running.add(slug)

    def finish(self, slug: str) -> None:
        with self._lock:
            self.running.discard(slug)
            cell = self.cells[slug]
            self.finished_steps += cell.protocol.steps * len(cell.protocol.seeds) - self.prior[slug]
            self.done += 1
        self.refresh()

    def note(self, line: str) -> None:
        """A line above the display (a finished or failed cell)."""
        if not self.bar.disable:
            self.bar.write(line)

    def refresh(self) -> None:
        with self._lock:
            in_flight = sum(max(_last_step(self.run_dirs[s]) * len(self.cells[s].protocol.seeds) - self.prior[s], 0)
                            for s in self.running)
            self.bar.n = self.bar.initial + self.finished_steps + in_flight
            self.bar.set_postfix(done=self.done, running=len(self.running),
                                 left=self.total - self.done - len(self.running))

    def _poll(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self.refresh()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.refresh()
        self.bar.close()


# -------------------------------------------------------------------------------------- backends
def _sequential(tasks: list[tuple[Cell, Path]], suite: str, protocol: str,
                progress: SweepProgress) -> Iterator[tuple[Cell, list[dict[str, Any]] | BaseException]]:
    for cell, run_dir in tasks:
        progress.start(cell.slug)
        try:
            yield cell, train_cell(suite, protocol, cell, str(run_dir))
        except Exception as error:  # noqa: BLE001 - a failed cell is reported; the sweep goes on
            yield cell, error


def _futures(submit: Any, tasks: list[tuple[Cell, Path]], suite: str, protocol: str, progress: SweepProgress,
             limit: int) -> Iterator[tuple[Cell, list[dict[str, Any]] | BaseException]]:
    pending = {submit(suite, protocol, cell, str(run_dir)): cell for cell, run_dir in tasks}
    for cell in list(pending.values())[:limit]:
        progress.start(cell.slug)
    started = min(limit, len(tasks))
    for future in concurrent.futures.as_completed(pending):
        cell = pending[future]
        if started < len(tasks):  # the next queued cell takes the freed slot
            progress.start(tasks[started][0].slug)
            started += 1
        error = future.exception()
        yield cell, (error if error is not None else future.result())


def start_ray(address: str | None) -> None:
    """Connect to the Ray cluster at ``address`` (None: start a local Ray instance), unless Ray already runs here.

    Call it before JAX computes anything in this process, as ``omiga bench`` does before it builds the suite
    (building a cell whose compute dtype is 'auto' asks JAX for its device): a local instance starts its processes
    by a fork that runs Python in the child, which may deadlock once JAX's threads run, and JAX warns that it may.
    """
    try:
        import ray
    except ImportError:
        raise OmigaInputError("--backend", "ray is not installed (pip install 'omiga[ray]')") from None
    if ray.is_initialized():
        return
    try:
        ray.init(address=address, log_to_driver=False)
    except ConnectionError as error:  # what ray.init raises when no cluster answers at the address
        message = str(error).strip()
        first_line = message.splitlines()[0] if message else "connection failed"
        raise OmigaInputError("--address", f"no Ray cluster reachable at {address!r}: {first_line}") from None


def _ray_submit(address: str | None, cpus_per_run: float) -> tuple[Any, int]:
    """A submit function running :func:`train_cell` as a Ray task, and how many run at once on the cluster."""
    start_ray(address)
    import ray

    remote = ray.remote(num_cpus=cpus_per_run, max_retries=0)(train_cell)
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // cpus_per_run))
    return (lambda *args: remote.remote(*args).future()), slots


def core_slices(cores: list[int], workers: int) -> list[set[int]]:
    """Split the CPUs this process may use into ``workers`` disjoint, near-equal slices (with more workers than
    CPUs, worker ``i`` gets CPU ``i mod len(cores)``)."""
    if workers >= len(cores):
        return [{cores[i % len(cores)]} for i in range(workers)]
    size, extra = divmod(len(cores), workers)
    starts = [i * size + min(i, extra) for i in range(workers + 1)]
    return [set(cores[starts[i]:starts[i + 1]]) for i in range(workers)]


def _init_worker(parent: int, slices: Any) -> None:
    """Process-pool initialiser: tie this worker to the sweep (:func:`_die_with`), then bind it to the next free CPU
    slice (none without CPU affinity) before it imports JAX. XLA sizes its CPU thread pool by the CPUs a process may
    use and ignores ``intra_op_parallelism_threads``, so unpinned workers would each start one thread per core and
    fight over them."""
    _die_with(parent)
    if slices is not None:
        os.sched_setaffinity(0, slices.get())


def _die_with(parent: int) -> None:
    """End this process as soon as ``parent`` (the sweep) has ended, however it ended: a worker that trained on
    after a ``kill -9`` of its sweep would hold its cell's lock, so the next sweep could not resume the cell, and
    its training would never be recorded. On Linux the kernel kills it (``PR_SET_PDEATHSIG``: when the thread that
    started it ends, which for a pool worker is the sweep's, as ``submit`` starts them); everywhere, and in case
    that fails, a thread checks every :data:`PARENT_POLL_SECONDS` that the parent is still there."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)

    def watch() -> None:
        while os.getppid() == parent:   # a process whose parent has ended is adopted by another (init, a subreaper)
            time.sleep(PARENT_POLL_SECONDS)
        os._exit(1)

    if os.getppid() != parent:   # the sweep ended before the kernel was asked to watch it
        os._exit(1)
    threading.Thread(target=watch, name="omiga-parent-watch", daemon=True).start()


def _worker_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """``workers`` spawned processes that end with this one, each bound to its own slice of this process's CPUs
    (where the OS can; on macOS and Windows XLA's threads share the cores)."""
    context = multiprocessing.get_context("spawn")
    slices = None
    if hasattr(os, "sched_setaffinity"):
        slices = context.Queue()
        for cpus in core_slices(sorted(os.sched_getaffinity(0)), workers):
            slices.put(cpus)
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                                                  initargs=(os.getpid(), slices))


def run_sweep(suite: Suite, protocol: str = "reduced", runs_dir: str | Path = "runs/bench",
              records_dir: str | Path = "results/records", backend: Backend = "local", workers: int = 1,
              address: str | None = None, cpus_per_run: float = 1.0, progress: bool = True,
              cells: list[Cell] | None = None) -> SweepResult:
    """Train and record every cell of ``suite``'s ``protocol`` that has no complete records yet.

    Args:
        suite: the suite (see :mod:`omiga.bench.suites`).
        protocol: "full", "reduced" or "custom" (a YAML ``groups`` list).
        runs_dir: where run folders (checkpoints, logs) go.
        records_dir: where records go (``<records>/<suite>/<protocol>/<cell>/seed<k>.json``).
        backend: "local" or "ray" (a local Ray instance is best started first, with :func:`start_ray`, before JAX
            runs in this process).
        workers: local backend: cells trained at once (1: in this process).
        address: ray backend: the cluster's address (None: a local Ray instance).
        cpus_per_run: ray backend: CPUs reserved per cell.
        progress: show the sweep's progress display.
        cells: a subset of the protocol's cells (default: all).
    """
    if backend not in BACKENDS:
        raise OmigaInputError("--backend", f"must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers < 1:
        raise OmigaInputError("--workers", f"must be an integer >= 1, got {workers}")
    if cpus_per_run <= 0:
        raise OmigaInputError("--cpus-per-run", f"must be > 0, got {cpus_per_run}")
    all_cells = suite.cells(protocol) if cells is None else cells
    todo = [c for c in all_cells if not is_recorded(records_dir, suite.name, protocol, c)]
    result = SweepResult(cells=len(all_cells), skipped=len(all_cells) - len(todo))
    for cell in list(todo):   # a finished run folder is read back instead: its record counts every call's time
        shared = None if _finished(run_dir_of(runs_dir, cell), cell.protocol.steps) else \
            shared_records(records_dir, suite.name, protocol, cell)
        if shared is not None:
            for record in shared[1]:
                write_record(record_path(records_dir, suite.name, protocol, cell.slug, record["seed"]), record)
            result.copied[cell.slug] = shared[0]
            todo.remove(cell)
    if not todo:
        return result
    tasks = [(c, run_dir_of(runs_dir, c)) for c in todo]
    display = SweepProgress(todo, result.skipped, {c.slug: d for c, d in tasks}, progress)
    try:
        if backend == "ray":
            submit, slots = _ray_submit(address, cpus_per_run)
            outcomes = _futures(submit, tasks, suite.name, protocol, display, slots)
        elif workers > 1:
            pool = _worker_pool(workers)
            outcomes = _futures(functools.partial(pool.submit, train_cell), tasks, suite.name, protocol, display, workers)
        else:
            outcomes = _sequential(tasks, suite.name, protocol, display)
        for cell, outcome in outcomes:
            if isinstance(outcome, BaseException):
                result.failed[cell.slug] = f"{type(outcome).__name__}: {outcome}".splitlines()[0]
                display.note(f"{cell.slug}: failed: {result.failed[cell.slug]}")
            else:
                for record in outcome:
                    write_record(record_path(records_dir, suite.name, protocol, cell.slug, record["seed"]), record)
                result.finished.append(cell.slug)
                returns = [r["final"]["return_mean"] for r in outcome]
                display.note(f"{cell.slug}: final return {statistics.mean(returns):.1f} over {len(returns)} seeds "
                             f"(behaviour {outcome[0]['behaviour_return']['mean']:.1f})")
            display.finish(cell.slug)
    finally:
        display.close()
        if backend == "local" and workers > 1:
            pool.shutdown(wait=True, cancel_futures=True)
    return result
