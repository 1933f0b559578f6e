"""Sweeps on a Dask cluster (tooling/cluster.py): the same results, saving, stopping and resuming as a local
sweep.  Needs the optional extra ``distributed``; skipped, with its reason, without it.

Run:  python -m pytest -q tooling/test_cluster.py
"""

import concurrent.futures
import dataclasses
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from maxher import Config
from tooling import cluster, runs
from tooling.test_cli import interrupted_cli, metrics, run_cli

distributed = pytest.importorskip("distributed", reason="Dask's distributed is an optional extra "
                                                        "(pip install -r requirements-extra.txt)")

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
    whole = run_cli(*flags, "--out", tmp_path / "whole")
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
            distributed.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as local, \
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
