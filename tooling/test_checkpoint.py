"""Tests of tooling/checkpoint.py: a run stopped and trained again from its checkpoint has the numbers of a run
never stopped."""

import dataclasses
import pickle

import numpy as np
import pytest

import maxher
from maxher import train
from tooling.checkpoint import Checkpoint, filled, unfilled
from tooling.config import RunConfig as Config


@pytest.mark.parametrize("cfg", [Config(dim=1, strategy="max", episodes=12, seed=3),
                                 Config(dim=2, strategy="random", episodes=12, seed=1),
                                 Config(dim=2, strategy="future", episodes=12, seed=2, dtype="float32"),
                                 Config(dim=1, strategy="future", episodes=12, seed=4, batch_size=16, updates=3,
                                        replay_k=4, normalise=True, target_update="episode", buffer_size=300)],
                         ids=["1D max", "2D random", "2D future float32", "1D baselines' recipe, R wrapped"])
def test_a_stopped_run_resumes_from_its_checkpoint_bit_for_bit(cfg, tmp_path):
    """Catches a checkpoint that misses any state the next episodes read (a Generator, the env's, epsilon, R, the
    archive random draws from, Adam's moments, the recorder's rows, the recipe's arrays beside R and its input
    statistics): a run stopped after episode 7, with a checkpoint every 4 episodes, trained again from it, against
    the run never stopped."""
    train = maxher.train  # a RunConfig names its recipe where it asks for one
    whole = train(cfg)
    checkpoint, done = Checkpoint(tmp_path / "c.pkl", every=4), []
    cut = train(cfg, callback=lambda m, row: done.append(m), should_stop=lambda: len(done) >= 7, checkpoint=checkpoint)
    assert cut["interrupted"] and len(cut["episode"]) == 7
    seen = []
    again = train(cfg, callback=lambda m, row: seen.append(m), checkpoint=checkpoint)
    assert seen[0] == 5  # it went on from the checkpoint of episode 4, not from the start
    for key in maxher.METRICS:
        if key != "wall_time":
            assert np.array_equal(whole[key], again[key], equal_nan=True), key
    for net in ("actor", "critic", "actor_targ", "critic_targ"):
        assert np.array_equal(getattr(whole["agent"], net).params.flat, getattr(again["agent"], net).params.flat)
    assert np.array_equal(whole["agent"].critic_opt.v, again["agent"].critic_opt.v)


def test_a_checkpoint_of_other_code_another_run_or_no_checkpoint_at_all(tmp_path):
    """Catches a checkpoint reused by other code (its key) or another config, and a broken file read as one (or
    failing its run at every rerun)."""
    cfg = Config(dim=1, strategy="future", episodes=4, seed=0)
    train(cfg, checkpoint=Checkpoint(tmp_path / "c.pkl", every=2, key="code A"))
    seen = []
    train(cfg, callback=lambda m, row: seen.append(m), checkpoint=Checkpoint(tmp_path / "c.pkl", 2, "code B"))
    assert seen == [1, 2, 3, 4]  # stale: trained afresh
    with pytest.raises(ValueError, match="the checkpoint of another run"):
        train(dataclasses.replace(cfg, seed=1), checkpoint=Checkpoint(tmp_path / "c.pkl", 2, "code B"))
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")  # named, and trained afresh (not an error at every rerun)
    bad = Checkpoint(tmp_path / "bad.pkl")
    assert bad.current(cfg) == 0 and "bad.pkl is not a readable checkpoint" in bad.damaged
    assert len(train(cfg, checkpoint=bad)["episode"]) == 4
    with pytest.raises(ValueError, match="every must be a positive integer"):
        Checkpoint(tmp_path / "c.pkl", every=0)


def test_a_checkpoint_head_is_read_alone_and_a_ring_is_kept_as_its_filled_rows(tmp_path):
    """Catches a checkpoint that must be read whole to say whether it is current, and a replay buffer pickled with
    its empty preallocated rows (534 MB for FetchPush's 10^6), or brought back other than it was."""
    cfg = Config(dim=1, strategy="future", episodes=4, seed=0)
    checkpoint = Checkpoint(tmp_path / "c.pkl", every=2, key="code A")
    assert checkpoint.read() is None and checkpoint.current(cfg) == 0
    train(cfg, checkpoint=checkpoint)
    assert checkpoint.read()["episode"] == 4 and checkpoint.current(cfg) == 4
    assert Checkpoint(tmp_path / "c.pkl", key="code B").current(cfg) == 0  # other code
    with pytest.raises(ValueError, match="the checkpoint of another run"):
        checkpoint.current(dataclasses.replace(cfg, seed=1))
    for n in (3, 10, 25):  # part filled, exactly full, wrapped round
        ring = maxher.ReplayBuffer(2, 1, 1, size=10)
        for i in range(n):
            ring.add(maxher.Batch.one(np.full(2, i + 1.0), np.ones(1), -1.0, np.zeros(2), np.ones(1), i % 2))
        back = unfilled(pickle.loads(pickle.dumps(filled(vars(ring), ring.n))), ring.size)
        assert back.keys() == vars(ring).keys()
        for name, value in vars(ring).items():
            assert np.array_equal(back[name], value) and np.asarray(back[name]).dtype == np.asarray(value).dtype, name
    big = Config(dim=1, strategy="future", episodes=2, seed=0, n_eval=0, buffer_size=1_000_000)
    train(big, checkpoint=Checkpoint(tmp_path / "big.pkl", every=1))  # R: 6 arrays of 10^6 rows, 48 MB
    assert (tmp_path / "big.pkl").stat().st_size < 1_000_000  # its few hundred filled rows kept, not 10^6


def test_a_full_disk_keeps_the_previous_checkpoint_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    """Catches a checkpoint that cannot be written ending the run (a finished run's history lost for a file that is
    only a convenience), or one that leaves the previous checkpoint half-written."""
    import errno

    from tooling import checkpoint as module

    cfg = Config(dim=1, strategy="future", episodes=9, seed=5)
    ck = Checkpoint(tmp_path / "c.pkl", every=3)
    writes = []

    def full_after_one(path, write):  # the first checkpoint is written, then the disk is full
        if writes:
            raise OSError(errno.ENOSPC, "No space left on device")
        writes.append(path)
        return atomic_write(path, write)

    atomic_write = module.atomic_write
    monkeypatch.setattr(module, "atomic_write", full_after_one)
    hist = train(cfg, checkpoint=ck)
    assert len(hist["episode"]) == 9 and not hist["failed"]
    (line,) = capsys.readouterr().err.strip().splitlines()  # said once, not at every due checkpoint
    assert "cannot write the checkpoint" in line and "after episode 6" in line and "the previous one stays" in line
    assert ck.read()["episode"] == 3  # the one written before the disk filled, whole
    assert np.array_equal(hist["eval_success"], train(cfg)["eval_success"])


def test_a_checkpoint_whose_state_is_cut_short_is_named_and_the_run_starts_afresh(tmp_path):
    """Catches a checkpoint whose head reads but whose state does not failing its run for ever (every --resume)."""
    cfg = Config(dim=1, strategy="max", episodes=6, seed=2)
    ck, done = Checkpoint(tmp_path / "c.pkl", every=2), []
    train(cfg, callback=lambda m, row: done.append(m), should_stop=lambda: len(done) >= 4, checkpoint=ck)
    with open(ck.path, "rb") as f:
        head_only = len(pickle.dumps(pickle.load(f), protocol=pickle.HIGHEST_PROTOCOL))
    with open(ck.path, "r+b") as f:
        f.truncate(head_only + 100)  # the head whole, the state cut
    assert ck.read()["episode"] == 4 and ck.current(cfg) == 0 and "not a readable checkpoint" in ck.damaged
    seen = []
    again = train(cfg, callback=lambda m, row: seen.append(m), checkpoint=ck)
    assert seen[0] == 1 and np.array_equal(again["eval_success"], train(cfg)["eval_success"])
    with open(ck.path, "r+b") as f:
        f.truncate(10)  # the head cut too (a study's checkpoint as a kill left it): afresh again, not an error
    assert ck.current(cfg) == 0 and "not a readable checkpoint" in ck.damaged
    assert len(train(cfg, checkpoint=ck)["episode"]) == 6
