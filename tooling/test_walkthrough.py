"""Tests for tooling/walkthrough.py, what experiments.ipynb calls to watch the code at work: each check must pass
on the real code and fail on a training loop that breaks what it checks.

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
"""

import inspect

import pytest

import maxher
from maxher import Config
from tooling import walkthrough


def test_algorithm_beside_train_finds_every_line_in_order_and_fails_out_of_order(monkeypatch):
    """Catches a listing that passes whatever train() does: reorder two of its lines and it must fail."""
    pairs = walkthrough.algorithm_beside_train()
    assert len(pairs) == len(walkthrough.ALGORITHM_1) and pairs[0][1].startswith("agent = Agent(")
    source = inspect.getsource(maxher.train).splitlines()
    store = next(i for i, line in enumerate(source) if "buffer.add(new)" in line)
    relabel = next(i for i, line in enumerate(source) if "t, goals = relabel(ep, ctx)" in line)
    source[store], source[relabel] = source[relabel], source[store]
    monkeypatch.setattr(walkthrough.inspect, "getsource", lambda obj: "\n".join(source))
    with pytest.raises(AssertionError, match="does not follow Alg. 1's order"):
        walkthrough.algorithm_beside_train()


def test_watch_update_order_passes_alg_1_and_catches_the_actor_updated_first(monkeypatch):
    """Catches a watcher that cannot fail: an optimisation step that updates the actor before the critic."""
    seen = walkthrough.watch_update_order()
    assert seen["steps"] > 0 and len(seen["lengths"]) == 3
    assert maxher.compute_loss_q.__name__ == "compute_loss_q"  # the spies were taken off again

    def actor_first(agent, batch, cfg, bounds):
        loss_pi, grads_pi = maxher.compute_loss_pi(agent, batch.o, batch.g)
        agent.actor_opt.step(grads_pi)
        loss_q, grads_q = maxher.compute_loss_q(agent, batch, cfg.gamma, bounds)
        agent.critic_opt.step(grads_q)
        maxher.soft_update(agent.critic_targ, agent.critic, cfg.tau)
        maxher.soft_update(agent.actor_targ, agent.actor, cfg.tau)
        return loss_q, loss_pi

    monkeypatch.setattr(maxher, "optimise", actor_first)
    with pytest.raises(AssertionError):
        walkthrough.watch_update_order()


def test_probe_records_the_goal_max_her_picks_and_leaves_the_registry_as_it_was():
    """Catches a probe that records another goal than Max HER's pick, or leaves its strategy registered."""
    records = walkthrough.probe_max_her(1, [0, 1], episodes=4)
    assert len(records) == 8 and "max-probe" not in maxher.STRATEGIES
    assert {r["kind"] for r in records} <= {"first", "middle", "wall", "last"}
    assert all(0 < r["time"] <= 1 for r in records)
    assert ["rho" in r for r in records] == [False, True, True, True] * 2  # from each run's second episode on
    plain = maxher.train(Config(dim=1, strategy="max", seed=0, episodes=4, n_eval=0))  # the same run, unprobed
    picked = [r["time"] for r in records[:4]]  # its goal's j/T, recorded by train() itself as relabel_time
    same = [abs(a - b) < 1e-12 for a, b, r in zip(picked, plain["relabel_time"], records) if r["kind"] != "wall"]
    assert same and all(same)  # (at a wall a state repeats, and train() records its first time)
