"""Sweeps on a Dask cluster (tooling/cluster.py): the same results, saving, stopping and resuming as a local
sweep.  Needs the optional extra ``distributed``; skipped, with its reason, without it.

Run:  python -m pytest -q tooling/test_cluster.py
"""

import concurrent.futures
import contextlib
import dataclasses
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tooling import cluster, runs
from tooling.test_cli import interrupted_cli, metrics, run_cli, session_processes
from tooling.config import RunConfig as Config

distributed = pytest.importorskip("distributed", reason="Dask's distributed is an optional extra "
                                                        "(pip install -r requirements-extra.txt)")

ROOT = Path(__file__).resolve().parent.parent
SWEEP = [Config(dim=1, strategy=s, seed=seed, episodes=15) for s in ("future", "max") for seed in (0, 1)]


def same_histories(a, b):
    """Every array of two lists of histories equal (NaN equal to NaN), wall time aside."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["config"] == y["config"]
        for key, value in x.items():
            if isinstance(value, np.ndarray) and key != "wall_time":
                assert np.array_equal(value, y[key], equal_nan=True), (x["config"]["strategy"], key)


def test_a_sweep_on_a_local_cluster_is_bit_identical_to_a_local_sweep():
    """Catches a cluster sweep whose numbers depend on where or in which order its runs ran."""
    with cluster.connect("local", workers=2) as (executor, stop):
        saved = []
        on_cluster = runs.run_many(SWEEP, executor=executor, stop=stop, on_done=lambda n, h: saved.append(n))
    assert saved == [1, 2, 3, 4]  # each run handed over as it arrived
    same_histories(on_cluster, runs.run_many(SWEEP, jobs=1))


def test_any_concurrent_futures_executor_runs_a_sweep():
    """Catches run_many tied to Dask: a standard library executor must do as well."""
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        same_histories(runs.run_many(SWEEP[:2], executor=pool), runs.run_many(SWEEP[:2], jobs=1))


def test_a_worker_with_other_code_is_a_failed_run_not_a_wrong_number():
    """Catches a cluster worker training with a different maxher.py than the one the sweep was planned with."""
    status, why = runs.train_submitted(SWEEP[0], "the digest of another commit", None)
    assert status == "failed" and "differ from these" in why and "\n" not in why
    assert runs.train_submitted(SWEEP[0], runs.code_digest(), None)[0] == "ok"


def test_ctrl_c_keeps_what_ran_and_resume_completes_it_bit_for_bit(tmp_path):
    """Catches Ctrl-C reaching the cluster's workers (they die with their runs), a stop that loses the running
    runs, or a resumed cluster sweep that differs from an uninterrupted local one."""
    flags = ["--dim", "2", "--strategy", "future", "--seeds", "4", "--episodes", "100", "--jobs", "2", "--quiet"]
    code, out, err, left = interrupted_cli(tmp_path / "cut", flags + ["--dask", "local"], signal.SIGINT,
                                           to_group=True, after_saved=1)
    assert code == 130 and not left, (code, left, err)
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("maxher.py: stopped by SIGINT: ")
    (run,) = (tmp_path / "cut").iterdir()
    saved = [runs.load_saved(p.parent) for p in run.glob("future/seed*/summary.json")]
    assert 1 <= sum(not h["interrupted"] for h in saved) < 4 and any(h["interrupted"] for h in saved)
    resumed = run_cli("--resume", run, "--quiet", "--dask", "local")
    assert resumed.returncode == 0, resumed.stderr
    assert run_cli(*flags, "--out", tmp_path / "whole").returncode == 0
    (reference,) = (tmp_path / "whole").iterdir()
    a, b = metrics(run), metrics(reference)
    assert sorted(a) == sorted(b) == [f"future/seed{s}" for s in range(4)]
    for name in a:
        for key in a[name]:
            assert np.array_equal(a[name][key], b[name][key], equal_nan=True), (name, key)


def test_a_killed_worker_is_a_failed_run_in_one_line_and_the_sweep_goes_on():
    """Catches a dead cluster worker hanging the sweep, taking the finished runs with it, or failing in a
    traceback: with retries off, its run fails with one line and the others finish."""
    import dask

    configs = [dataclasses.replace(SWEEP[0], episodes=150, seed=s) for s in range(3)]
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            distributed.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None,
                                     scheduler_kwargs=cluster.LOOPBACK_HTTP) as local, \
            distributed.Client(local) as client:
        stop = distributed.Event("test-stop", client=client)
        failed, done = [], []

        def kill_when_running():
            while not client.processing() or not any(client.processing().values()):
                time.sleep(0.05)
            time.sleep(0.5)
            for pid in client.run(os.getpid).values():
                os.kill(pid, signal.SIGKILL)

        killer = threading.Thread(target=kill_when_running, daemon=True)
        killer.start()
        out = runs.run_many(configs, executor=client.get_executor(), stop=stop,
                            on_done=lambda n, h: done.append(h["config"]["seed"]),
                            on_fail=lambda cfg, why: failed.append((cfg.seed, why)))
        killer.join()
    assert failed and all("KilledWorker" in why and "\n" not in why for _, why in failed), failed
    assert sorted(done + [seed for seed, _ in failed]) == [0, 1, 2] and len(out) == len(done)


def test_a_wrong_address_or_no_distributed_is_one_line_and_exit_2(tmp_path, monkeypatch):
    """Catches --dask with nothing at the address, or without the extra, failing in a traceback or leaving a
    run folder behind."""
    proc = run_cli("--dim", "1", "--episodes", "2", "--dask", "tcp://127.0.0.1:9", "--out", tmp_path / "a")
    assert proc.returncode == 2 and "--dask tcp://127.0.0.1:9: no Dask scheduler answered there" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "a").exists()
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if it were not installed
    with pytest.raises(ValueError, match="--dask needs Dask's distributed, an optional extra"):
        cluster.distributed()


# -- A cluster that goes away, and addresses that are not a scheduler (all on 127.0.0.1) --------------------------
def free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address", ["notanaddress", "", "tcp://127.0.0.1", "127.0.0.1:99999", "tcp://host name:1",
                                     "http://127.0.0.1:8786"])
def test_a_malformed_address_is_refused_before_any_lookup(address, tmp_path, monkeypatch):
    """Catches --dask notanaddress reaching a name lookup (it lived 23 s and printed Client.__del__'s traceback),
    and --dask '' training on the local pool with exit 0."""
    import socket

    def no_lookup(*args, **kwargs):
        raise AssertionError("a name was looked up")

    monkeypatch.setattr(socket, "getaddrinfo", no_lookup)
    monkeypatch.setattr(socket, "create_connection", no_lookup)
    with pytest.raises(ValueError, match="is not a scheduler address: give tcp://HOST:PORT"):
        cluster.parse_address(address)
    proc = run_cli("--episodes", "2", "--dask", address, "--out", tmp_path / "a")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "is not a scheduler address" in proc.stderr and not (tmp_path / "a").exists()


@pytest.mark.parametrize("peer, fragment", [
    ("silent", "something answers there, but no Dask scheduler: it sent no handshake within 1 s"),
    ("http", "something answers there, but not a Dask scheduler (it sent b'HTTP/1.0'"),
    ("hangs up", "the peer closed the connection without a Dask handshake"),
])
def test_an_address_that_is_not_a_scheduler_is_one_line_within_the_limit(peer, fragment):
    """Catches a peer that is not Dask hanging the sweep with no output (an HTTP server: still silent at 90 s), or
    its bytes read as a frame length ("Unable to allocate 3.07 EiB")."""
    import socket

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"tcp://127.0.0.1:{server.getsockname()[1]}"

        def answer():
            conn, _ = server.accept()
            with conn:
                if peer == "http":
                    conn.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")
                if peer != "hangs up":
                    time.sleep(3)

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        with pytest.raises(ValueError, match=re.escape(fragment)):
            cluster.probe_scheduler(address, wait=1)
        thread.join()


@pytest.fixture
def scheduler(tmp_path):
    """A `dask scheduler` and a `dask worker` of 2 processes on 127.0.0.1, each in a process group of its own:
    (address, the scheduler's process, the worker's process); all killed at the end."""
    import subprocess

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bin_dir = os.path.dirname(sys.executable)
    sched = subprocess.Popen([os.path.join(bin_dir, "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    worker = subprocess.Popen([os.path.join(bin_dir, "dask"), "worker", address, "--nthreads", "1", "--nworkers", "2",
                               "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.time() + 120
        with distributed.Client(address, timeout="60s") as client:
            while len(client.nthreads()) < 2 and time.time() < deadline:
                time.sleep(0.2)
        yield address, sched, worker
    finally:
        for proc in (sched, worker):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def started_cli(tmp_path, *flags):
    """The CLI in its own session, once its plan.json is written."""
    import subprocess

    proc = subprocess.Popen([sys.executable, str(ROOT / "maxher.py"), *map(str, flags), "--out", str(tmp_path),
                             "--quiet", "--no-plot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 600
    while not list(tmp_path.glob("*/plan.json")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    return proc


def test_a_lost_scheduler_fails_every_unfinished_run_in_one_line_each_and_exits_1(scheduler, tmp_path):
    """Catches a sweep that loses its scheduler exiting 0 with every run dropped (cancelled futures skipped), or
    printing Dask's CancelledError traceback."""
    address, sched, _ = scheduler
    proc = started_cli(tmp_path, "--seeds", "4", "--episodes", "300", "--dim", "2", "--jobs", "2", "--dask", address)
    time.sleep(3)
    os.killpg(sched.pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, err
    assert "Traceback" not in err and "Failed to reconnect" not in err, err
    lost = [line for line in err.splitlines() if "its Dask task was cancelled (the scheduler was lost" in line]
    assert 1 <= len(lost) <= 4 and "to run them again: python maxher.py --resume" in err, err
    (run,) = tmp_path.iterdir()
    for line in lost:  # the workers share this file system: a checkpoint they wrote is said, and kept (a worker
        # outlives its scheduler and may write one after the line: "nothing of it was saved" is of that moment)
        seed = re.search(r"max seed (\d+) failed", line)[1]
        checkpoint = run / "max" / f"seed{seed}" / runs.CHECKPOINT
        said = re.search(r"its checkpoint after episode ([\d,]+) is in its folder, and --resume goes on from it", line)
        assert said is None or checkpoint.exists(), line
        assert said or line.endswith("nothing of it was saved"), line


def test_a_stop_with_no_live_worker_returns_within_seconds(scheduler, tmp_path):
    """Catches a stop that waits for ever for a worker to say "not started" (and a Ctrl-C that then does nothing)."""
    address, _, worker = scheduler
    proc = started_cli(tmp_path, "--seeds", "4", "--episodes", "300", "--dim", "2", "--jobs", "2", "--dask", address)
    time.sleep(3)
    os.killpg(worker.pid, signal.SIGKILL)
    time.sleep(2)
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=600)  # a hang guard only: the grace is runs.STOP_GRACE
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert err.count("failed: no Dask worker brought it back within 1") == 4, err  # 10 s and a poll's part
    assert "maxher.py: stopped by SIGINT: " in err and "--resume" in err



@pytest.mark.parametrize("stopped", [True, False], ids=["then Ctrl-C", "no stop"])
def test_a_frozen_scheduler_never_hangs_the_command(scheduler, tmp_path, stopped):
    """Catches a command blocked for ever on a scheduler that stopped answering (SIGSTOP: a host gone without
    closing its connections) in a call with no timeout, with or without a Ctrl-C."""
    address, sched, _ = scheduler
    proc = started_cli(tmp_path, "--seeds", "4", "--episodes", "300", "--dim", "2", "--jobs", "2", "--dask", address)
    time.sleep(3)
    os.killpg(sched.pid, signal.SIGSTOP)
    if stopped:
        time.sleep(1)
        os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=600)  # a hang guard only: the give-ups are runs.STOP_GRACE, runs.WORKERLESS
    assert "Traceback" not in err, err
    if stopped:
        assert proc.returncode == 130 and "maxher.py: stopped by SIGINT: " in err, err
        lost = "failed: no Dask worker brought it back within 1"  # 10 s and a question's part
        assert all("(its scheduler does not answer)" in line for line in err.splitlines() if lost in line), err
    else:
        assert proc.returncode == 1, err
        lost = f"failed: the Dask scheduler has not answered for {runs.WORKERLESS:g} s"
    assert 1 <= err.count(lost) <= 4 and "--resume" in err, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_while_the_local_cluster_starts_is_honoured(tmp_path, sig):
    """Catches a Ctrl-C dropped while the LocalCluster starts (SIGINT was ignored then) and the sweep run to its
    end, or SIGTERM then ending in Dask's "Nanny failed to start" traceback: the signal is sent to the whole
    group as soon as plan.json is written, which is just before the cluster starts."""
    proc = started_cli(tmp_path, "--seeds", "4", "--episodes", "300", "--dim", "2", "--jobs", "2", "--dask", "local")
    os.killpg(proc.pid, sig)
    out, err = proc.communicate(timeout=600)
    time.sleep(0.2)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"maxher.py: stopped by {signal.Signals(sig).name}: " in err, err
    assert not session_processes(proc.pid)
