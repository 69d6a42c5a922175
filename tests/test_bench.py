"""The sweep runner: suites, one record per run and seed, kill -9 and resume, the Ray backend."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import multiprocessing
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from helpers import jax_cache_env, save_hopper_shaped_dataset

from omiga import devices
from omiga.bench.records import REQUIRED, load_records, read_record, record_path
from omiga.bench.runner import (LOCK_FILE, WALL_FILE, _device, _devices_of, _exclusive, _logged_rates, _timed_call,
                                _train_seconds, _typical_rate, _worker_pool, cell_state, core_slices, is_recorded,
                                run_dir_of, run_sweep, train_cell)
from omiga.bench.suites import PROTOCOLS, get_suite, load_suite_file, named_suites
from omiga.errors import OmigaInputError

REPO = Path(__file__).resolve().parents[1]
STEPS, SEEDS = 200, (0, 1)


def _write_suite(tmp_path: Path, dataset: Path, algos: tuple[str, ...] = ("bc", "omiga"),
                 overrides: str = "{hidden: [16, 16]}",
                 protocol: str = f"{{steps: {STEPS}, seeds: {list(SEEDS)}, eval_every: 100, eval_episodes: 2, "
                                 "checkpoint_every: 50}") -> Path:
    """Two algorithms x two seeds on a tiny Hopper-shaped dataset (small networks, real MaMuJoCo evaluation)."""
    path = tmp_path / "tiny.yaml"
    path.write_text(f"""
name: tiny
groups:
  - algos: [{", ".join(algos)}]
    datasets: ["{dataset}"]
    overrides: [{overrides}]
    protocol: {protocol}
""")
    return path


@pytest.fixture
def tiny_suite(tmp_path: Path) -> Path:
    return _write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"))


def _bench(suite: Path, runs: Path, records: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), **jax_cache_env(), **(env or {})}
    return subprocess.Popen([sys.executable, "-m", "omiga", "bench", str(suite), "--protocol", "custom",
                             "--runs", str(runs), "--records", str(records), "--no-progress", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_named_suites_build_every_protocol():
    suites = named_suites()
    assert {"table1-mujoco", "table1-smac", "mixed-smac", "ablation-w", "alpha", "alpha-auto", "precision", "precision-depth", "policy", "baselines", "smoke"} <= set(suites)
    for suite in suites.values():
        for protocol in suite.groups:
            assert protocol in PROTOCOLS
            cells = suite.cells(protocol)
            assert cells and len({c.slug for c in cells}) == len(cells)
    full = suites["table1-mujoco"].cells("full")
    assert {c.algo for c in full} >= {"omiga", "bc", "bcq-ma", "cql-ma", "icq", "omar"}
    assert all(c.protocol.steps == 1_000_000 and len(c.protocol.seeds) == 5 and c.protocol.eval_episodes == 32
               for c in full)
    # the reduced protocol keeps full-length OMIGA and BC runs on the medium and medium-replay datasets
    long = [c for c in suites["table1-mujoco"].cells("reduced") if c.protocol.steps == 1_000_000]
    assert {(c.algo, c.dataset) for c in long} == {(a, f"{t}-{q}") for a in ("bc", "omiga")
                                                   for t in ("ant-2x4", "hopper-3x1", "halfcheetah-6x1")
                                                   for q in ("medium", "medium-replay")}
    alpha = suites["alpha"].cells("reduced")
    assert sorted({dict(c.overrides)["alpha"] for c in alpha}) == [0.5, 1.0, 2.0, 10.0, 50.0]
    # the SMAX suites train on the full 1000-episode datasets (the paper's size) in both protocols
    smax_reduced = {c.dataset for c in suites["table1-smac"].cells("reduced")}
    assert smax_reduced >= {"smax-6h_vs_8z-good", "smax-6h_vs_8z-medium", "smax-6h_vs_8z-poor"}
    assert smax_reduced == {c.dataset for c in suites["table1-smac"].cells("full")}
    assert not any(d.endswith("-lite") for d in smax_reduced)


def test_alpha_auto_suite_compares_auto_with_fixed_alphas_and_the_papers_settings():
    """Issue 59's suite: alpha 'auto' and fixed 1, 3, 10 on the six full medium and medium-replay MaMuJoCo datasets,
    the two headroom datasets and two SMAX datasets, 200k steps x 3 seeds; the paper's settings are among those
    cells (10; 1 on HalfCheetah-medium) but on 6h_vs_8z-poor, where its alpha 2 is one more cell; no cell trains
    another's run folder."""
    suite = named_suites()["alpha-auto"]
    cells = suite.cells("reduced")
    datasets = {f"{t}-{q}" for t in ("ant-2x4", "hopper-3x1", "halfcheetah-6x1") for q in ("medium", "medium-replay")}
    datasets |= {"hopper-3x1-expert-eps70-lite", "halfcheetah-6x1-expert-eps70-lite", "smax-6h_vs_8z-medium",
                 "smax-6h_vs_8z-poor"}
    alphas = {d: {dict(c.overrides)["alpha"] for c in cells if c.dataset == d} for d in datasets}
    assert {c.dataset for c in cells} == datasets and {c.algo for c in cells} == {"omiga"}
    assert all(alphas[d] == {"auto", 1.0, 3.0, 10.0} | ({2.0} if d == "smax-6h_vs_8z-poor" else set()) for d in datasets)
    assert all(c.trained_config()["alpha"] in alphas[c.dataset] for c in
               dataclasses.replace(suite.groups["reduced"][0], overrides=({},)).cells())   # the paper's settings
    assert all((c.protocol.steps, len(c.protocol.seeds)) == (200_000, 3) for c in cells)
    assert len({c.run_key for c in cells}) == len(cells) == 41
    assert {c.dataset for c in suite.cells("full")} == datasets


def test_the_papers_per_dataset_settings_apply_unless_given():
    """alpha 1 on HalfCheetah-medium and 2 on 6h_vs_8z-poor (their lite variants too, not the mixes), learning rates
    1e-4 on 2c_vs_64zg, only for algorithms with those options, and never over an option the user set."""
    from omiga.train.run import dataset_defaults

    assert dataset_defaults("halfcheetah-6x1-medium", "omiga") == {"alpha": 1.0}
    assert dataset_defaults("halfcheetah-6x1-medium-lite", "omiga-local-w") == {"alpha": 1.0}
    assert dataset_defaults("halfcheetah-6x1-medium-replay", "omiga") == {}
    assert dataset_defaults("halfcheetah-6x1-medium-expert-lite", "omiga") == {}
    assert dataset_defaults("runs/halfcheetah-6x1-medium.h5", "omiga") == {}   # a file is not a registry name
    assert dataset_defaults("smax-6h_vs_8z-poor-lite", "omiga") == {"alpha": 2.0}
    assert dataset_defaults("smax-6h_vs_8z-poor", "omiga", given={"alpha"}) == {}
    assert dataset_defaults("smax-6h_vs_8z-medium-poor", "omiga") == {}
    assert dataset_defaults("smax-6h_vs_8z-poor", "bc") == {}
    assert dataset_defaults("smax-2c_vs_64zg-standin-good", "omiga") == {"q_lr": 1e-4, "v_lr": 1e-4, "policy_lr": 1e-4}
    assert dataset_defaults("hopper-3x1-medium", "omiga") == {}


GROUP = "name: x\ngroups:\n  - algos: [omiga, bc]\n    datasets: [hopper-3x1-medium-lite]\n"


@pytest.mark.parametrize("body, needle", [
    ("name: x\ngroups:\n  - algos: [nope]\n    datasets: [hopper-3x1-medium-lite]\n", "unknown algorithm 'nope'"),
    ("name: x\ngroups:\n  - algos: [omiga]\n    datasets: [hopper-3x1-medium-lite]\n    protocol: {steps: 0}\n",
     "protocol.steps: must be an integer >= 1"),
    ("name: x\ngroups:\n  - algos: [omiga]\n    datasets: [hopper-3x1-medium-lite]\n    overrides: [{alpha: -1}]\n",
     "--alpha"),
    ("name: x\ngroups:\n  - algos: [omiga]\n    datasets: [hopper-3x1-medium-lite]\n    overrides: [{nope: 1}]\n",
     "unknown option(s) nope"),
    ("name: x\ngroups:\n  - algos: [omiga]\n    datasets: [no-such-dataset]\n", "neither a registry dataset"),
    ("name: x\ngroups:\n  - algos: [omiga]\n    dataset: [hopper-3x1-medium-lite]\n",
     "groups[0]: unknown key(s) dataset (known: algos, datasets, overrides, dataset_overrides, protocol)"),
    # every mapping of the schema refuses a key it does not know, naming what it knows
    ("name: x\ncustom:\n  - algos: [omiga]\n    datasets: [hopper-3x1-medium-lite]\n",
     "unknown key(s) custom (known: name, description, reduced_note, full, reduced, groups)"),
    (GROUP + "    dataset_overrides: {hopper-3x1-medium-lite: {alpah: 5.0}}\n",
     "groups[0] dataset_overrides.hopper-3x1-medium-lite: unknown option(s) alpah (options of omiga, bc: hidden, "),
    (GROUP + "    dataset_overrides: {hopper-3x1-medium: {alpha: 5.0}}\n",
     "groups[0] dataset_overrides: unknown dataset(s) hopper-3x1-medium (the group's datasets: hopper-3x1-medium-lite)"),
    (GROUP + "    dataset_overrides: {hopper-3x1-medium-lite: {alpha: -1}}\n", "--alpha: must be"),
    (GROUP + "    protocol: {steps: 10, nope: 1}\n", "groups[0]: protocol: unknown option 'nope' (known: steps, seeds, "),
    ("name: x\n", "has no groups"),
    ("name: [x\n", "not valid YAML"),
    ("name: x\ngroups:\n  - algos: [omiga, omiga]\n    datasets: [hopper-3x1-medium-lite]\n", "appears twice"),
])
def test_bad_suite_files_fail_with_one_line_naming_the_file(tmp_path, body, needle):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(OmigaInputError) as error:
        load_suite_file(path)
    message = str(error.value)
    assert "\n" not in message and str(path) in message and needle in message


def test_dataset_overrides_apply_to_the_algorithms_that_have_the_option(tmp_path):
    path = tmp_path / "per-dataset.yaml"
    path.write_text(GROUP + "    dataset_overrides: {hopper-3x1-medium-lite: {alpha: 5.0, hidden: [32, 32]}}\n")
    cells = {c.algo: dict(c.overrides) for c in load_suite_file(path).cells("custom")}
    assert cells == {"omiga": {"alpha": 5.0, "hidden": [32, 32]}, "bc": {"hidden": [32, 32]}}


def test_unknown_suite_and_protocol():
    with pytest.raises(OmigaInputError, match="unknown suite 'nope'"):
        get_suite("nope")
    with pytest.raises(OmigaInputError, match="no 'full' protocol"):
        get_suite("smoke").cells("full")


def test_a_run_resumed_elsewhere_names_each_device_once():
    calls = [{"seconds": None, "commit": "a", "device": "cpu (A)"}, {"seconds": 5.0, "commit": "a", "device": "cpu (B)"},
             {"seconds": 1.0, "commit": None, "device": None}, {"seconds": 9.0, "commit": "b", "device": "cpu (A)"}]
    assert _devices_of(calls) == "cpu (A); cpu (B)"
    assert _devices_of([{"seconds": 3.0, "commit": "a"}]) == _device()   # calls from before the per-call device


def test_training_time_is_summed_over_log_rows(tmp_path):
    (tmp_path / "metrics.csv").write_text("step,seed,loss,steps_per_second\n"
                                          "100,0,1.0,50.0\n100,1,1.0,50.0\n300,0,1.0,100.0\n300,1,1.0,100.0\n")
    assert _train_seconds(_logged_rates(tmp_path)) == pytest.approx(100 / 50 + 200 / 100)


def test_a_suspended_stretch_does_not_stand_for_the_runs_speed(tmp_path):
    """A row whose chunk spanned a SIGSTOP logs a tiny rate: train_seconds keeps it, the run's it/s does not."""
    rows = [(1000, 40.0), (2000, 42.0), (3000, 0.5), (4000, 41.0), (5000, 39.0)]
    (tmp_path / "metrics.csv").write_text("step,seed,loss,steps_per_second\n" +
                                          "".join(f"{step},{seed},1.0,{rate}\n" for step, rate in rows for seed in (0, 1)))
    assert _train_seconds(_logged_rates(tmp_path)) == pytest.approx(sum(1000 / rate for _, rate in rows))
    assert _typical_rate(_logged_rates(tmp_path)) == 40.0
    assert _logged_rates(tmp_path / "missing") == [] and _typical_rate([]) is None


def test_a_call_keeps_its_wall_time_current_while_it_runs(tmp_path):
    path = tmp_path / WALL_FILE
    calls = [{"seconds": 7.0, "commit": "a", "device": "cpu (A)"}]
    entered = time.perf_counter()
    with _timed_call(path, calls, {"commit": "b", "device": "cpu (B)"}, beat=0.05):
        assert json.loads(path.read_text())[-1]["seconds"] == 0.0   # written before the body runs
        time.sleep(0.5)
        beating = json.loads(path.read_text())   # what a kill -9 now would leave
        # a recent beat (0.3 s of the 0.5 s slept, slack for a loaded machine), never past the time spent inside
        inside = time.perf_counter() - entered
        assert beating[0] == calls[0] and beating[-1]["commit"] == "b"
        assert 0.3 <= beating[-1]["seconds"] <= round(inside, 2) + 0.01
    final = json.loads(path.read_text())
    assert len(final) == 2 and final == calls and final[-1]["seconds"] >= 0.5
    with pytest.raises(RuntimeError), _timed_call(path, calls, {"commit": "c", "device": "cpu (C)"}, beat=60):
        raise RuntimeError("training failed")
    assert [c["commit"] for c in json.loads(path.read_text())] == ["a", "b", "c"]   # a failed call counts too


def test_a_cell_with_an_unreadable_checkpoint_says_so(tmp_path):
    (cell,) = [c for c in get_suite("smoke").cells("reduced") if c.algo == "bc"]
    folder = run_dir_of(tmp_path / "runs", cell)
    folder.mkdir(parents=True)
    (folder / "checkpoint.msgpack").write_bytes(b"half a checkpoint")
    state = cell_state(tmp_path / "runs", tmp_path / "records", "smoke", "reduced", cell)
    assert state.startswith("partly trained: ") and "checkpoint.msgpack" in state and "corrupt or truncated" in state


def test_sweep_killed_midway_resumes_without_losing_or_duplicating_records(tmp_path, tiny_suite):
    runs, records = tmp_path / "runs", tmp_path / "records"
    suite = load_suite_file(tiny_suite)
    cells = suite.cells("custom")
    first = run_dir_of(runs, cells[0])
    started = time.time()
    process = _bench(tiny_suite, runs, records)
    deadline = started + 240
    while not (first / "checkpoint.msgpack").exists():  # killed in the middle of the first cell's training
        assert process.poll() is None, process.stdout.read()
        assert time.time() < deadline, "the sweep never wrote a checkpoint"
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not any(records.rglob("seed*.json")), "a record was written before its run finished"
    (killed,) = json.loads((first / WALL_FILE).read_text())   # the killed call still says where it trained
    assert killed["device"] and killed["commit"] and 0.0 <= killed["seconds"] < time.time() - started
    partly, new = (cell_state(runs, records, "tiny", "custom", c) for c in cells)
    assert re.fullmatch(r"partly trained: step [\d,]+ of [\d,]+", partly) and new == "new"

    second = _bench(tiny_suite, runs, records, "--workers", "2")  # the process pool resumes one, starts the other
    output, _ = second.communicate(timeout=600)
    assert second.returncode == 0, output
    assert ("2 cells, 0 already recorded, 0 copied from suites that recorded the same training, 2 finished now, "
            "0 failed") in output
    files = sorted(records.rglob("*"))
    assert [p.relative_to(records).as_posix() for p in files if p.is_file()] == sorted(
        f"tiny/custom/{c.slug}/seed{s}.json" for c in cells for s in SEEDS)  # nothing else: no temporary files
    for cell in cells:
        for seed in SEEDS:
            record = read_record(record_path(records, "tiny", "custom", cell.slug, seed))
            assert record["seed"] == seed and record["algo"] == cell.algo and record["overrides"] == {"hidden": [16, 16]}
            assert [e["step"] for e in record["evaluations"]] == [100, 200] and record["final"]["step"] == STEPS
            assert record["task"] == "Hopper-3x1" and record["quality"] == "custom"
            assert record["train_seconds"] > 0 and record["iterations_per_s"] > 0
            assert not Path(record["train_config"]["out_dir"]).is_absolute()
            # the critic's return estimate checked against the bounds of the data's rewards, BC having none
            check = record["value_check"]
            if cell.algo == "bc":
                assert check is None
            else:
                assert check["metrics"] == ["q_tot"] and check["diverged_at"] is None
                assert check["bounds"][0] <= 0.0 < check["bounds"][1] and check["limits"][1] > check["bounds"][1]
    # the interrupted run resumed from its checkpoint: the same numbers as an uninterrupted one
    clean = run_sweep(suite, "custom", tmp_path / "clean-runs", tmp_path / "clean-records", progress=False,
                      cells=[cells[0]])
    assert clean.finished == [cells[0].slug]
    for seed in SEEDS:
        resumed = read_record(record_path(records, "tiny", "custom", cells[0].slug, seed))
        fresh = read_record(record_path(tmp_path / "clean-records", "tiny", "custom", cells[0].slug, seed))
        assert resumed["evaluations"] == fresh["evaluations"]
        # it/s depends on the machine and the cores XLA may use: the record names them (this process's affinity)
        assert f"{len(os.sched_getaffinity(0))} of {os.cpu_count()} CPU cores" in fresh["device"]
        assert devices.cpu_model() in fresh["device"] and "bf16 matrix units" in fresh["device"]
        # the run killed midway and resumed by the worker pool (pinned cores) names its calls' devices, the killed first
        assert resumed["device"].split("; ")[0] == killed["device"]
        assert all(devices.cpu_model() in part for part in resumed["device"].split("; "))

    again = _bench(tiny_suite, runs, records)
    output, _ = again.communicate(timeout=300)
    assert again.returncode == 0
    assert "2 already recorded, 0 copied from suites that recorded the same training, 0 finished now" in output
    assert len(load_records([records])) == 4

    # killed after the final checkpoint but before results.json and the records: re-running trains nothing
    # and records the final evaluation that the checkpoint holds
    (first / "results.json").unlink()
    for seed in SEEDS:
        record_path(records, "tiny", "custom", cells[0].slug, seed).unlink()
    assert run_sweep(suite, "custom", runs, records, progress=False).finished == [cells[0].slug]
    for seed in SEEDS:
        restored = read_record(record_path(records, "tiny", "custom", cells[0].slug, seed))
        fresh = read_record(record_path(tmp_path / "clean-records", "tiny", "custom", cells[0].slug, seed))
        assert restored["evaluations"] == fresh["evaluations"] and restored["final"] == fresh["final"]


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended but not yet reaped by whoever adopted it, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:   # reaped meanwhile; or no /proc (macOS), where signal 0 is all there is to ask
        return not Path("/proc/self").exists()


def _lock_holder_pid(folder: Path) -> int | None:
    try:
        return json.loads((folder / LOCK_FILE).read_text())["pid"]
    except (OSError, ValueError, KeyError):   # not locked yet, or its holder still writing its name
        return None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="elsewhere the watchdog thread ends the workers "
                                                                 "(test_a_worker_whose_parent_is_gone_ends_itself)")
def test_workers_of_a_killed_sweep_end_with_it_and_the_next_sweep_resumes_their_cells(tmp_path):
    """kill -9 of ``omiga bench --workers 2`` while both workers train: the workers end at once (left alive, they
    would train on with no sweep to record their cells, holding the cells' locks), so the next sweep resumes both
    cells instead of refusing them as being trained. The workers are stopped (SIGSTOP) before the kill, so that
    they cannot end by finishing their short cells: only their sweep's end can end them."""
    runs, records = tmp_path / "runs", tmp_path / "records"
    suite_file = _write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"), ("bc",),
                              "{hidden: [16, 16]}, {hidden: [8, 8]}",
                              "{steps: 4000, seeds: [0, 1], eval_every: 0, eval_episodes: 2, checkpoint_every: 500}")
    cells = load_suite_file(suite_file).cells("custom")
    folders = [run_dir_of(runs, c) for c in cells]
    process = _bench(suite_file, runs, records, "--workers", "2")
    deadline = time.time() + 240
    stopped: dict[Path, int] = {}   # each worker is stopped at its cell's first checkpoint, so neither can finish
    try:
        while len(stopped) < len(folders):   # while the other cell's worker is still compiling
            for folder in folders:
                pid = _lock_holder_pid(folder)
                if folder not in stopped and pid is not None and (folder / "checkpoint.msgpack").exists():
                    os.kill(pid, signal.SIGSTOP)
                    stopped[folder] = pid
            assert process.poll() is None, process.stdout.read()
            assert time.time() < deadline, "the sweep never checkpointed both cells"
            time.sleep(0.02)
        workers = list(stopped.values())
        assert len(set(workers)) == 2 and process.pid not in workers and all(_alive(pid) for pid in workers)
        process.send_signal(signal.SIGKILL)
        process.wait()
        killed = time.time()
        while any(_alive(pid) for pid in workers) and time.time() < killed + 5:
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in workers), "workers outlived their sweep"
    finally:
        for pid in filter(_alive, stopped.values()):
            os.kill(pid, signal.SIGKILL)
    assert not any((f / "results.json").exists() for f in folders)
    assert all(cell_state(runs, records, "tiny", "custom", c).startswith("partly trained: step ") for c in cells)

    second = _bench(suite_file, runs, records, "--workers", "2")
    output, _ = second.communicate(timeout=600)
    assert second.returncode == 0, output
    assert "2 finished now, 0 failed" in output
    for folder in folders:   # resumed: the killed call and this one trained in the folder
        assert len(json.loads((folder / WALL_FILE).read_text())) == 2
    assert len(load_records([records])) == 2 * len(SEEDS)


WATCHED_CHILD = textwrap.dedent("""
    import os, subprocess, sys, time
    if sys.argv[1] == "parent":   # start the child, say its pid, wait to be killed
        child = subprocess.Popen([sys.executable, "-c", sys.argv[2], "child", sys.argv[2]], stdout=subprocess.PIPE,
                                 text=True)
        assert child.stdout.readline() == "watching\\n"
        print(child.pid, flush=True)
        time.sleep(600)
    from omiga.bench.runner import _die_with
    sys.platform = "darwin"   # as on macOS: no PR_SET_PDEATHSIG, only the watchdog thread
    _die_with(os.getppid())
    print("watching", flush=True)
    time.sleep(600)
""")


def test_a_worker_whose_parent_is_gone_ends_itself(tmp_path):
    """Where the kernel cannot end a pool worker with its sweep (not Linux), the worker's watchdog thread does."""
    parent = subprocess.Popen([sys.executable, "-c", WATCHED_CHILD, "parent", WATCHED_CHILD], stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    child = int(parent.stdout.readline())
    try:
        assert _alive(child)
        parent.kill()
        parent.wait()
        killed = time.time()
        while _alive(child) and time.time() < killed + 5:
            time.sleep(0.05)
        assert not _alive(child), "the worker outlived its parent"
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)


HOLD_LOCK = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from omiga.bench.runner import _exclusive
    with _exclusive(Path(sys.argv[1])):
        print("held", flush=True)
        time.sleep(600)
""")


def test_a_cell_lock_is_refused_while_its_holder_lives_and_taken_over_once_it_is_gone(tmp_path):
    folder = tmp_path / "cell"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(folder)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(OmigaInputError) as refused, _exclusive(folder):
            pass
        # the refusal names who trains the cell
        assert f"another sweep is training this cell now (pid {holder.pid} on {socket.gethostname()} since " in \
            str(refused.value)
    finally:
        holder.kill()
        holder.wait()
    assert _lock_holder_pid(folder) == holder.pid   # the dead holder's name is still in the file
    with _exclusive(folder):   # and its lock went with it
        assert _lock_holder_pid(folder) == os.getpid()


def test_a_file_system_without_locks_is_one_line_naming_the_lock(tmp_path, monkeypatch):
    import errno

    def unsupported(*_):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(fcntl, "flock", unsupported)
    with pytest.raises(OmigaInputError, match=r"bench\.lock: cannot be locked \(No locks available\): put --runs on "
                                              r"a file system with file locks$"), _exclusive(tmp_path):
        pass


def _minimal_record(algo: str, seed: int, step: int, algo_config: dict) -> dict:
    """The least a record of the schema holds: one final evaluation at ``step``."""
    final = {"step": step, "return_mean": 0.0, "return_std": 0.0}
    return {**{k: "" for k in REQUIRED}, "schema": "omiga.run/1", "algo": algo, "seed": seed, "evaluations": [final],
            "final": final, "behaviour_return": {"mean": 0.0}, "algo_config": algo_config}


def test_a_record_of_another_step_count_is_not_done(tmp_path, tiny_suite):
    """Valid records of the cell's config count as done at the protocol's step count only."""
    cell = load_suite_file(tiny_suite).cells("custom")[0]
    config = json.loads(json.dumps(cell.trained_config()))
    for steps, done in ((STEPS, True), (STEPS // 2, False)):
        for seed in SEEDS:
            path = record_path(tmp_path, "tiny", "custom", cell.slug, seed)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(_minimal_record(cell.algo, seed, steps, config)))
            assert read_record(path)["final"]["step"] == steps   # valid: only the step count decides
        assert is_recorded(tmp_path, "tiny", "custom", cell) is done


def test_suites_share_the_run_folder_of_the_same_training():
    """alpha 10 (the default) on HalfCheetah-medium-replay and alpha 1 (the paper's) on HalfCheetah-medium are
    ablation-w's OMIGA; precision's compute dtypes, and a real change of setting or protocol, are folders of
    their own."""
    suites = named_suites()
    precision = suites["precision"].cells("reduced")
    fp32 = {c.run_key for c in precision if dict(c.overrides)["compute_dtype"] == "float32"}
    bf16 = {c.run_key for c in precision if dict(c.overrides)["compute_dtype"] == "bfloat16"}
    assert len(fp32) == 6 and len(bf16) == 6 and not fp32 & bf16
    ablation = {c.run_key for c in suites["ablation-w"].cells("reduced") if c.algo == "omiga"}
    alpha = {dict(c.overrides)["alpha"]: c.run_key for c in suites["alpha"].cells("reduced")
             if c.dataset == "halfcheetah-6x1-medium-replay-lite"}
    assert alpha[10.0] in ablation and all(alpha[a] not in ablation for a in (0.5, 1.0, 2.0, 50.0))
    # on HalfCheetah-medium the paper's alpha is 1: that alpha cell, and no other, is ablation-w's OMIGA
    alpha_medium = {dict(c.overrides)["alpha"]: c.run_key for c in suites["alpha"].cells("reduced")
                    if c.dataset == "halfcheetah-6x1-medium-lite"}
    assert alpha_medium[1.0] in ablation and all(alpha_medium[a] not in ablation for a in (0.5, 2.0, 10.0, 50.0))
    # the paper's alpha 2 on 6h_vs_8z-poor is what omiga uses there anyway: the same folder as no override
    cell = next(c for c in suites["table1-smac"].cells("reduced") if c.algo == "omiga" and c.dataset == "smax-6h_vs_8z-poor")
    assert dataclasses.replace(cell, overrides=(("alpha", 2),)).run_key == dataclasses.replace(cell, overrides=()).run_key
    assert dataclasses.replace(cell, overrides=(("alpha", 3.0),)).run_key != cell.run_key
    longer = dataclasses.replace(cell, protocol=dataclasses.replace(cell.protocol, eval_episodes=8))
    assert longer.run_key != cell.run_key


def test_an_auto_dtype_cell_has_one_run_folder_on_every_kind_of_machine(monkeypatch):
    """'auto' resolves per machine, but the folder is named by what was asked: a cell resumed on another kind of
    machine finds its run (and goes on in that machine's dtype), while an explicit dtype is a folder of its own."""
    cell = next(c for c in named_suites()["precision"].cells("reduced") if dict(c.overrides)["compute_dtype"] == "float32")
    auto = dataclasses.replace(cell, overrides=(("compute_dtype", "auto"),))
    keys = {}
    for units in (False, True):
        monkeypatch.setattr(devices, "has_bf16_matrix_units", lambda units=units: units)
        keys[units] = (auto.run_key, cell.run_key)
    assert keys[False] == keys[True]
    assert auto.run_key != cell.run_key


def test_a_second_suite_reads_a_shared_cell_back_without_training(tmp_path):
    runs, records = tmp_path / "runs", tmp_path / "records"
    first = load_suite_file(_write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"), ("bc",)))
    assert run_sweep(first, "custom", runs, records, progress=False).finished
    cell = first.cells("custom")[0]
    folder = run_dir_of(runs, cell)
    trained = (folder / "results.json").stat().st_mtime_ns
    second_file = tmp_path / "second.yaml"   # the same training, with the default compute dtype spelled out
    second_file.write_text((tmp_path / "tiny.yaml").read_text().replace("name: tiny", "name: second")
                           .replace("{hidden: [16, 16]}", "{hidden: [16, 16], compute_dtype: float32}"))
    second = load_suite_file(second_file)
    assert run_dir_of(runs, second.cells("custom")[0]) == folder
    assert cell_state(runs, records, "second", "custom", second.cells("custom")[0]) == "trained, to be recorded"
    assert run_sweep(second, "custom", runs, records, progress=False).finished
    assert cell_state(runs, records, "second", "custom", second.cells("custom")[0]) == "done"
    assert (folder / "results.json").stat().st_mtime_ns == trained, "the shared cell was trained again"
    calls = json.loads((folder / WALL_FILE).read_text())
    assert len(calls) == 2 and calls[0]["commit"] and calls[1]["commit"] is None  # the second call only read it back
    by_suite = {(r["suite"], r["seed"]): r for r in load_records([records])}
    for seed in SEEDS:
        assert by_suite["second", seed]["final"] == by_suite["tiny", seed]["final"]
        assert by_suite["second", seed]["train_config"]["out_dir"] == cell.run_key
        assert by_suite["second", seed]["commit"] == calls[0]["commit"]   # the code that trained it
        assert by_suite["second", seed]["wall_seconds"] == pytest.approx(sum(c["seconds"] for c in calls), abs=0.1)
    # while one sweep trains in the folder, another is refused with one line, and nothing is touched
    with _exclusive(folder), pytest.raises(OmigaInputError, match="another sweep is training this cell now"):
        train_cell("second", "custom", cell, str(folder))


def test_a_shared_cell_whose_run_folder_was_deleted_is_copied_from_the_records_not_trained(tmp_path):
    """Records are kept, run folders need not be: a third suite of the same training copies another suite's
    records, relabelled as its own, while a cell that differs (another seed set) trains."""
    import shutil

    runs, records = tmp_path / "runs", tmp_path / "records"
    first = load_suite_file(_write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"), ("bc",)))
    run_sweep(first, "custom", runs, records, progress=False)
    cell = first.cells("custom")[0]
    shutil.rmtree(run_dir_of(runs, cell))
    third_file = tmp_path / "third.yaml"
    third_file.write_text((tmp_path / "tiny.yaml").read_text().replace("name: tiny", "name: third")
                          .replace("{hidden: [16, 16]}", "{hidden: [16, 16], compute_dtype: float32}"))
    third = load_suite_file(third_file)
    same = third.cells("custom")[0]
    assert cell_state(runs, records, "third", "custom", same) == "recorded by suite tiny, to be copied"
    result = run_sweep(third, "custom", runs, records, progress=False)
    assert result.copied == {same.slug: "tiny"} and not result.finished
    assert not run_dir_of(runs, cell).exists(), "the shared cell was trained again"
    by_suite = {(r["suite"], r["seed"]): r for r in load_records([records])}
    for seed in SEEDS:
        copied, original = by_suite["third", seed], by_suite["tiny", seed]
        assert (copied["cell"], copied["label"], copied["overrides"]) == (same.slug, same.label, dict(same.overrides))
        relabelled = ("suite", "cell", "label", "overrides")
        assert {k: v for k, v in copied.items() if k not in relabelled} == \
            {k: v for k, v in original.items() if k not in relabelled}
    assert cell_state(runs, records, "third", "custom", same) == "done"
    one_seed = dataclasses.replace(cell, protocol=dataclasses.replace(cell.protocol, seeds=(0,)))
    assert cell_state(runs, records, "fourth", "custom", one_seed) == "new"


def test_ray_backend_on_a_local_ray_instance_starts_ray_before_jax(tmp_path):
    """``omiga bench --backend ray`` on the local Ray instance it starts: one cell (BC, two seeds) trains as a Ray
    task and the driver writes its records. Ray starts before JAX runs in the driver, so neither the driver nor the
    Ray workers warn that os.fork() may deadlock; JAX would run first without that, because the suite's OMIGA cell
    (already recorded) has an 'auto' compute dtype, which asks JAX for its device, and its records are compared
    with its config through omiga.train."""
    import shutil

    pytest.importorskip("ray")
    runs, records = tmp_path / "runs", tmp_path / "records"
    suite_file = _write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"), ("bc", "omiga"),
                              "{hidden: [16, 16], compute_dtype: auto}")
    suite = load_suite_file(suite_file)
    bc, omiga = suite.cells("custom")
    assert run_sweep(suite, "custom", runs, records, progress=False, cells=[omiga]).finished == [omiga.slug]
    ray_dir = Path(tempfile.mkdtemp(prefix="ray"))   # a short path: Ray's sockets there must fit 107 characters
    try:
        # Ray runs its workers at nice 15; next to other work that made this test ten times slower
        process = _bench(suite_file, runs, records, "--backend", "ray",
                         env={"RAY_TMPDIR": str(ray_dir), "RAY_worker_niceness": "0"})
        output, _ = process.communicate(timeout=600)
        workers = [path.read_text() for path in ray_dir.glob("ray/session_*/logs/worker-*.err")]
    finally:
        shutil.rmtree(ray_dir, ignore_errors=True)
    assert process.returncode == 0, output
    assert "2 cells, 1 already recorded, 0 copied from suites that recorded the same training, 1 finished now" in output
    assert workers and any(":task_name:train_cell" in log for log in workers)   # the task's worker logged here
    assert "os.fork()" not in output and not [log for log in workers if "os.fork()" in log], output
    trained = [r for r in load_records([records]) if r["cell"] == bc.slug]
    assert sorted((r["algo"], r["seed"]) for r in trained) == [("bc", 0), ("bc", 1)]
    assert all(r["final"]["step"] == STEPS and [e["step"] for e in r["evaluations"]] == [100, 200] for r in trained)


@pytest.mark.parametrize(("cores", "workers", "sizes"), [(2, 2, [1, 1]), (16, 2, [8, 8]), (5, 2, [3, 2]), (16, 3, [6, 5, 5])])
def test_core_slices_split_the_cpus_into_disjoint_near_equal_parts(cores, workers, sizes):
    slices = core_slices(list(range(10, 10 + cores)), workers)
    assert [len(s) for s in slices] == sizes
    assert set().union(*slices) == set(range(10, 10 + cores))
    assert sum(len(s) for s in slices) == cores   # disjoint


def test_core_slices_with_more_workers_than_cpus_share_them_round_robin():
    assert core_slices([4, 7], 3) == [{4}, {7}, {4}]


def _affinity(barrier) -> tuple[int, frozenset[int]]:
    barrier.wait(timeout=120)   # both tasks run at once, so on both workers
    return os.getpid(), frozenset(os.sched_getaffinity(0))


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_process_pool_workers_are_bound_to_their_own_cpu_slice():
    expected = [frozenset(s) for s in core_slices(sorted(os.sched_getaffinity(0)), 2)]
    pool = _worker_pool(2)
    with multiprocessing.get_context("spawn").Manager() as manager:
        barrier = manager.Barrier(2)
        try:
            seen = dict(f.result(timeout=180) for f in [pool.submit(_affinity, barrier) for _ in range(2)])
        finally:
            pool.shutdown()
    assert len(seen) == 2
    assert sorted(seen.values(), key=sorted) == sorted(expected, key=sorted)


def test_unreachable_ray_cluster_is_one_line_naming_the_address(tmp_path, monkeypatch):
    """ray.init's ConnectionError (what Ray raises for an address with no cluster) becomes one line on --address."""
    ray = pytest.importorskip("ray")

    def refuse(address=None, **_):
        raise ConnectionError(f"Failed to connect to Ray cluster at {address}\nmore detail")

    monkeypatch.setattr(ray, "init", refuse)
    suite = load_suite_file(_write_suite(tmp_path, save_hopper_shaped_dataset(tmp_path / "hopper.h5"), ("bc",)))
    with pytest.raises(OmigaInputError, match=r"^--address: no Ray cluster reachable at '10\.0\.0\.9:6379': "
                                              r"Failed to connect to Ray cluster at 10\.0\.0\.9:6379$"):
        run_sweep(suite, "custom", tmp_path / "runs", tmp_path / "records", backend="ray", address="10.0.0.9:6379",
                  progress=False)
    assert not (tmp_path / "records").exists() or not any((tmp_path / "records").rglob("*.json"))


def test_algos_takes_an_algorithm_by_its_name_or_its_folder_form(tmp_path, capsys):
    """``--algos omiga-wo-w`` (the form --dry-run prints in run folders) selects omiga-w/o-w like its own name."""
    from omiga.cli.main import main

    def dry_run(algos: str, status: int = 0) -> list[str]:
        assert main(["bench", "ablation-w", "--dry-run", "--algos", algos, "--datasets", "halfcheetah-6x1-medium-lite",
                     "--runs", str(tmp_path / "runs"), "--records", str(tmp_path / "records")]) == status
        out = capsys.readouterr()
        return [line.split(":")[0] for line in out.out.splitlines()] if status == 0 else out.err.splitlines()

    assert dry_run("omiga-wo-w") == dry_run("omiga-w/o-w") == ["halfcheetah-6x1-medium-lite/omiga-wo-w"]
    assert dry_run("omiga,omiga-local-w") == ["halfcheetah-6x1-medium-lite/omiga", "halfcheetah-6x1-medium-lite/omiga-local-w"]
    assert dry_run("omiga-wow", status=2) == ["omiga: error: --algos: not in the suite: omiga-wow"]


def test_a_record_trained_with_another_config_is_stale_and_trains_again(tmp_path):
    """A record from before a paper setting applied (alpha 10 on HalfCheetah-medium, now 1) is not done: the dry
    run names the difference and the sweep trains the cell again; an 'auto' dtype accepts either dtype."""
    from omiga.bench.suites import Cell, Protocol

    cell = Cell("omiga", "halfcheetah-6x1-medium-lite", (("compute_dtype", "auto"),),
                Protocol(steps=100, seeds=(0,), eval_every=0, checkpoint_every=100))
    config = json.loads(json.dumps({**cell.trained_config(), "compute_dtype": "bfloat16"}))
    path = record_path(tmp_path, "stale", "custom", cell.slug, 0)
    path.parent.mkdir(parents=True)
    record = _minimal_record("omiga", 0, 100, config)
    path.write_text(json.dumps(record))
    assert is_recorded(tmp_path, "stale", "custom", cell)
    path.write_text(json.dumps({**record, "algo_config": {**config, "alpha": 10.0}}))
    assert not is_recorded(tmp_path, "stale", "custom", cell)
    assert "stale: recorded with alpha 10.0 (now 1.0): trains again" in cell_state(tmp_path / "runs", tmp_path, "stale", "custom", cell)
    # A field added since counts only where its config says the record trained otherwise (ICQ's weight clip).
    icq = Cell("icq", "hopper-3x1-medium-lite", (), Protocol(steps=100, seeds=(0,), eval_every=0, checkpoint_every=100))
    unclipped = {k: v for k, v in json.loads(json.dumps(icq.trained_config())).items() if k != "critic_weight_clip"}
    assert icq.config_differences(unclipped) == ["critic_weight_clip inf (now 1.0)"]
    assert icq.config_differences({k: v for k, v in unclipped.items() if k != "beta_actor"}) == \
        ["critic_weight_clip inf (now 1.0)"]
    # A record from before the policy distribution existed fitted a tanh-Gaussian: stale on continuous actions,
    # current on discrete ones, where the distribution plays no part.
    bc = Cell("bc", "hopper-3x1-medium-lite", (), Protocol(steps=100, seeds=(0,), eval_every=0, checkpoint_every=100))
    before = {k: v for k, v in json.loads(json.dumps(bc.trained_config())).items() if k != "policy_distribution"}
    assert bc.config_differences(before) == ["policy_distribution tanh-gaussian (now laplace)"]
    assert bc.config_differences(before, discrete=True) == []
    # A record made while the Gaussian was the default is stale too, now that the Laplace is.
    assert bc.config_differences({**before, "policy_distribution": "gaussian"}) == ["policy_distribution gaussian (now laplace)"]
    bc_path = record_path(tmp_path, "stale", "custom", bc.slug, 0)
    bc_path.parent.mkdir(parents=True)
    bc_path.write_text(json.dumps({**record, "algo_config": before, "env": "mamujoco"}))
    assert not is_recorded(tmp_path, "stale", "custom", bc)
    bc_path.write_text(json.dumps({**record, "algo_config": before, "env": "smax"}))
    assert is_recorded(tmp_path, "stale", "custom", bc)


def test_a_record_on_a_dataset_rebuilt_since_is_stale_in_the_sweep_and_the_report(tmp_path):
    """A run on a registered dataset whose registry checksum changed since (SMAX's datasets after the reward
    became SMAC's) trained on other data: the sweep trains the cell again and the report marks it."""
    from omiga.bench.cells import stale_differences
    from omiga.bench.suites import Cell, Protocol
    from omiga.datasets.registry import load_registry

    name = "hopper-3x1-medium-lite"
    checksum = load_registry()["datasets"][name]["checksum"]
    cell = Cell("bc", name, (), Protocol(steps=100, seeds=(0,), eval_every=0, checkpoint_every=100))
    config = json.loads(json.dumps(cell.trained_config()))
    path = record_path(tmp_path, "rebuilt", "custom", cell.slug, 0)
    path.parent.mkdir(parents=True)
    record = {**_minimal_record("bc", 0, 100, config), "dataset": name, "env": "mamujoco", "overrides": {}}
    path.write_text(json.dumps({**record, "dataset_checksum": checksum}))
    assert is_recorded(tmp_path, "rebuilt", "custom", cell)
    assert stale_differences(read_record(path)) == ()
    path.write_text(json.dumps({**record, "dataset_checksum": "0" * 64}))
    assert not is_recorded(tmp_path, "rebuilt", "custom", cell)
    rebuilt = f"dataset rebuilt since (checksum {'0' * 12}, now {checksum[:12]})"
    assert f"stale: recorded with {rebuilt}: trains again" in cell_state(tmp_path / "runs", tmp_path, "rebuilt", "custom", cell)
    assert stale_differences(read_record(path)) == (rebuilt,)
