"""Tests for maxher.  Each compares the code with something independent of it:
centred finite differences, values worked out by hand, or a plain re-derivation.

Run:  python -m pytest -q
"""

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gymgoal
import maxher
import nets
import optimal
import sweep
from classroom import constant_critic_agent
from envs import Box, PointGoalEnv
from maxher import (STRATEGIES, Agent, Batch, Config, Episode, RelabelContext, bellman_target,
                    compute_loss_pi, compute_loss_q, first_reach, max_her_scores, policy, q_value,
                    relabel_stats, relabelled_transitions, run_many, trailing_mean, train)
from nets import MLP, Adam, soft_update

HERE = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------
# Finite differences (the independent reference for every gradient)
# ----------------------------------------------------------------------------
def numerical_grad(f, x, h=1e-6):
    """Centred finite differences of the scalar f() with respect to array x (in place)."""
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        x[i] = old + h
        f_plus = f()
        x[i] = old - h
        f_minus = f()
        x[i] = old
        grad[i] = (f_plus - f_minus) / (2 * h)
    return grad


def rel_error(a, b):
    return np.max(np.abs(a - b) / np.maximum(1e-8, np.abs(a) + np.abs(b)))


# ----------------------------------------------------------------------------
# nets.py
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("sizes", [[3, 5, 2], [4, 7, 6, 1], [2, 3, 3, 3, 4]])
@pytest.mark.parametrize("out_activation", [None, "tanh"])
def test_mlp_backward_matches_finite_differences(sizes, out_activation):
    """Catches a wrong backward pass (a missing ReLU mask or tanh', a transposed weight gradient) in any layer."""
    rng = np.random.default_rng(len(sizes) + (out_activation is None))
    net = MLP(sizes, out_activation=out_activation, rng=rng)
    x = rng.normal(size=(6, sizes[0]))
    w = rng.normal(size=(6, sizes[-1]))  # L = sum(w * y): dL/dy = w

    def loss():
        return np.sum(w * net.forward(x)[0])

    _, cache = net.forward(x)
    grads, dx = net.backward(w, cache)
    assert list(grads) == list(net.params)
    for name in net.params:
        assert grads[name].shape == net.params[name].shape
        assert rel_error(grads[name], numerical_grad(loss, net.params[name])) < 1e-6, name
    assert rel_error(dx, numerical_grad(loss, x)) < 1e-6


def test_forward_keeps_nothing_on_the_network():
    """Two forwards, then the two backwards out of order: each uses its own cache."""
    rng = np.random.default_rng(0)
    net = MLP([3, 4, 1], rng=rng)
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    _, c1 = net.forward(x1)
    _, c2 = net.forward(x2)
    g2, _ = net.backward(np.ones((5, 1)), c2)
    g1, _ = net.backward(np.ones((5, 1)), c1)
    _, c1_fresh = net.forward(x1)
    g1_fresh, _ = net.backward(np.ones((5, 1)), c1_fresh)
    assert np.array_equal(g1.flat, g1_fresh.flat)
    assert not np.allclose(g1.flat, g2.flat)


def test_mlp_forward_by_hand():
    """Catches a forward pass that skips a bias, the ReLU or the tanh, or params that are not views of .flat."""
    net = MLP([2, 2, 1], out_activation="tanh", rng=np.random.default_rng(0))
    net.params["W1"] = [[1.0, -1.0], [2.0, 0.5]]
    net.params["b1"] = [0.0, -1.0]
    net.params["W2"] = [[0.5], [-2.0]]
    net.params["b2"] = [0.25]
    y, _ = net.forward(np.array([[1.0, 1.0]]))
    # hidden: relu([1+2, -1+0.5-1]) = [3, 0]; out: tanh(0.5*3 + 0.25)
    assert y[0, 0] == pytest.approx(np.tanh(1.75), abs=1e-15)
    assert net.params.flat[0] == 1.0  # params are views into one flat vector


def test_mlp_init_is_pytorch_default_and_seeded():
    """Catches an initialisation that ignores its Generator or uses another range than PyTorch's U(+-1/sqrt(fan_in))."""
    a = MLP([9, 20, 1], rng=np.random.default_rng(3))
    b = MLP([9, 20, 1], rng=np.random.default_rng(3))
    assert np.array_equal(a.params.flat, b.params.flat)
    assert np.abs(a.params["W1"]).max() <= 1 / 3 and np.abs(a.params["W2"]).max() <= 1 / np.sqrt(20)
    assert np.abs(a.params["W1"]).max() > 0.25  # really uses the whole U(-1/sqrt(9), 1/sqrt(9))


def test_mlp_rejects_bad_arguments():
    """Catches an MLP built silently from an unknown activation or a single layer width."""
    with pytest.raises(ValueError, match="out_activation"):
        MLP([2, 3, 1], out_activation="sigmoid")
    with pytest.raises(ValueError, match="sizes"):
        MLP([2])


def test_adam_first_two_steps_by_hand():
    """Catches Adam without bias correction, with eps in the wrong place, or with the moments updated wrongly."""
    p = MLP([1, 1], rng=np.random.default_rng(0))  # W1 (1, 1), b1 (1,)
    p.params["W1"] = [[1.0]]
    p.params["b1"] = [-2.0]
    opt = Adam(p.params, lr=0.1, betas=(0.9, 0.999), eps=1e-8)
    g = p.params.zeros_like()
    g.flat[:] = [0.5, -2.0]
    opt.step(g)
    # Step 1: m = 0.1 g, v = 0.001 g^2; m^ = g, v^ = g^2 -> theta -= 0.1 * g/(|g| + 1e-8)
    assert p.params["W1"][0, 0] == pytest.approx(1.0 - 0.1 * 0.5 / (0.5 + 1e-8), abs=1e-12)
    assert p.params["b1"][0] == pytest.approx(-2.0 + 0.1 * 2.0 / (2.0 + 1e-8), abs=1e-12)
    g.flat[:] = [1.0, 1.0]
    opt.step(g)
    # Step 2 for W1: m = 0.9*0.05 + 0.1*1 = 0.145, v = 0.999*0.00025 + 0.001*1 = 0.00124975
    # m^ = 0.145/0.19, v^ = 0.00124975/0.001999
    m_hat, v_hat = 0.145 / 0.19, 0.00124975 / 0.001999
    expected = 1.0 - 0.1 * 0.5 / (0.5 + 1e-8) - 0.1 * m_hat / (np.sqrt(v_hat) + 1e-8)
    assert p.params["W1"][0, 0] == pytest.approx(expected, abs=1e-12)
    # b1: m = 0.9*(-0.2) + 0.1 = -0.08, v = 0.999*0.004 + 0.001 = 0.004996
    m_hat, v_hat = -0.08 / 0.19, 0.004996 / 0.001999
    expected = -2.0 + 0.1 * 2.0 / (2.0 + 1e-8) - 0.1 * m_hat / (np.sqrt(v_hat) + 1e-8)
    assert p.params["b1"][0] == pytest.approx(expected, abs=1e-12)


def test_soft_update_by_hand():
    """Catches erratum 1 (the target becoming the online network) or tau applied to the wrong side of Eq. (7)."""
    src = MLP([1, 2], rng=np.random.default_rng(0))
    tgt = src.copy()
    src.params["W1"] = [[4.0, -2.0]]
    src.params["b1"] = [1.0, 0.0]
    tgt.params["W1"] = [[0.0, 2.0]]
    tgt.params["b1"] = [1.0, 10.0]
    soft_update(tgt, src, 0.25)  # Eq. (7): 0.25 * src + 0.75 * tgt
    assert np.array_equal(tgt.params["W1"], [[1.0, 1.0]])
    assert np.array_equal(tgt.params["b1"], [1.0, 7.5])
    assert np.array_equal(src.params["W1"], [[4.0, -2.0]])  # the source is untouched


def test_copy_is_independent():
    """Catches target networks that share memory with the online ones (Alg. 1, line 2)."""
    a = MLP([2, 3, 1], rng=np.random.default_rng(0))
    b = a.copy()
    assert np.array_equal(a.params.flat, b.params.flat)
    b.params["W1"][0, 0] += 1.0
    assert a.params["W1"][0, 0] != b.params["W1"][0, 0]


def test_pickled_network_keeps_its_parameters_as_views():
    """Worker processes receive networks by pickle: the entries must still be views of .flat."""
    import pickle

    a = MLP([2, 3, 1], out_activation="tanh", rng=np.random.default_rng(0))
    b = pickle.loads(pickle.dumps(a))
    x = np.array([[0.5, -1.0]])
    assert np.array_equal(a.forward(x)[0], b.forward(x)[0])
    b.params.flat[:] = 0.0  # through the flat vector ...
    assert np.all(b.params["W1"] == 0.0) and np.all(b.forward(x)[0] == 0.0)  # ... every layer sees it
    assert np.any(a.params["W1"] != 0.0)


def test_save_load_roundtrip_and_shape_mismatch(tmp_path):
    """Catches a save that loses parameters, a load that accepts wrong shapes or junk, and temp files left behind."""
    a = MLP([2, 3, 1], rng=np.random.default_rng(0))
    a.save(tmp_path / "a.npz")
    b = MLP([2, 3, 1], rng=np.random.default_rng(1)).load(tmp_path / "a.npz")
    assert np.array_equal(a.params.flat, b.params.flat)
    with pytest.raises(ValueError, match="needs"):
        MLP([2, 4, 1]).load(tmp_path / "a.npz")
    with pytest.raises(FileNotFoundError, match="no parameter file"):
        MLP([2, 3, 1]).load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable"):
        MLP([2, 3, 1]).load(tmp_path / "junk.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "junk.npz"]  # no temp files left


# ----------------------------------------------------------------------------
# envs.py
# ----------------------------------------------------------------------------
def put(env, pos, goal):
    """Start an episode with the robot at ``pos`` and the goal at ``goal``."""
    env.reset(seed=0)
    env._pos, env._goal = np.array(pos, dtype=float), np.array(goal, dtype=float)


def test_env_dynamics_1d_and_2d():
    """Catches dynamics other than s' = s + a dt, or an observation that is not the achieved goal."""
    env = PointGoalEnv(dim=1, dt=0.1)
    put(env, [1.0], [4.0])
    obs, r, term, trunc, info = env.step(np.array([0.5]))
    assert obs["observation"] == pytest.approx([1.05], abs=1e-15)  # s' = s + a dt
    assert np.array_equal(obs["achieved_goal"], obs["observation"])
    assert np.array_equal(obs["desired_goal"], [4.0])
    assert (r, term, trunc, info["is_success"]) == (-1.0, False, False, False)
    env = PointGoalEnv(dim=2, dt=0.5)
    put(env, [0.0, 0.0], [1.0, 1.0])
    obs, *_ = env.step(np.array([1.0, -0.5]))
    assert obs["observation"] == pytest.approx([0.5, -0.25], abs=1e-15)


def test_env_clips_actions_and_walls():
    """Catches actions that are not clipped to [-1, 1] and a robot that leaves the box."""
    env = PointGoalEnv(dim=1, dt=0.1)
    put(env, [0.0], [4.0])
    obs, *_ = env.step(np.array([7.0]))  # clipped to 1
    assert obs["observation"] == pytest.approx([0.1], abs=1e-15)
    put(env, [4.95], [0.0])
    obs, *_ = env.step(np.array([1.0]))  # the wall at +5
    assert obs["observation"][0] == 5.0
    env = PointGoalEnv(dim=2, dt=1.0)
    put(env, [-1.0, 1.0], [0.0, 0.0])
    obs, *_ = env.step(np.array([-1.0, 1.0]))
    assert np.array_equal(obs["observation"], [-1.5, 1.5])  # the 3 x 3 square's corner


def test_env_reward_and_termination_at_the_tolerance():
    """Catches an off-by-the-boundary tolerance (< instead of <=) and stepping after the episode ended."""
    env = PointGoalEnv(dim=1, dt=1.0, tolerance=0.25)  # binary fractions: exact arithmetic
    put(env, [0.0], [1.25])
    obs, r, term, trunc, info = env.step(np.array([1.0]))  # distance exactly 0.25: reached
    assert (r, term, trunc, info["is_success"]) == (100.0, True, False, True)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0]))
    put(env, [0.0], [1.5])
    obs, r, term, trunc, info = env.step(np.array([1.0]))  # distance 0.5: not reached
    assert (r, term, trunc, info["is_success"]) == (-1.0, False, False, False)
    env = PointGoalEnv(dim=2)
    d = np.array([[0.0, 0.05], [0.03, 0.04], [0.0, 0.0500001]])  # norms 0.05, 0.05, > 0.05
    assert env.compute_reward(d, np.zeros((3, 2)), {}).tolist() == [100.0, 100.0, -1.0]


def test_env_truncates_at_the_step_limit_without_terminating():
    """Catches a time limit reported as termination, or an episode that never ends."""
    env = PointGoalEnv(dim=1, max_steps=3)
    put(env, [-4.0], [4.0])
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_env_compute_reward_is_vectorised():
    """Catches a compute_reward that only works on one goal at a time or disagrees with compute_terminated."""
    env = PointGoalEnv(dim=2)
    rng = np.random.default_rng(0)
    ag = rng.uniform(-0.1, 0.1, size=(50, 2))
    g = rng.uniform(-0.1, 0.1, size=(50, 2))
    batch = env.compute_reward(ag, g, {})
    assert batch.shape == (50,)
    scalar = [env.compute_reward(ag[i], g[i], {}) for i in range(50)]
    assert np.array_equal(batch, scalar)
    assert set(batch) == {-1.0, 100.0}
    assert np.array_equal(env.compute_terminated(ag, g, {}), batch == 100.0)
    env1 = PointGoalEnv(dim=1)
    assert env1.compute_reward(np.array([[0.0], [1.0]]), np.array([[0.01], [0.0]]), {}).tolist() == [100.0, -1.0]


def test_step_pays_the_reward_that_compute_reward_defines():
    """One definition of the reward: a subclass overriding compute_reward changes step's reward too."""
    class Dense(PointGoalEnv):
        def compute_reward(self, achieved_goal, desired_goal, info):
            return -np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1)

    env = Dense(dim=1, dt=1.0)
    put(env, [0.0], [3.0])
    _, r, *_ = env.step(np.array([1.0]))
    assert r == -2.0


def test_env_seeding():
    """Catches an env whose reset(seed) does not reproduce, or whose unseeded reset restarts the stream."""
    def start(seed, dim=2):
        obs, _ = PointGoalEnv(dim=dim).reset(seed=seed)
        return np.concatenate([obs["observation"], obs["desired_goal"]])

    assert np.array_equal(start(5), start(5))
    assert not np.array_equal(start(5), start(6))
    assert np.array_equal(start(5, dim=1), start(5, dim=1))
    env = PointGoalEnv(dim=1)
    first = env.reset(seed=1)[0]["desired_goal"]
    second = env.reset()[0]["desired_goal"]  # continues the seeded stream
    assert first != second
    env2 = PointGoalEnv(dim=1)
    env2.reset(seed=1)
    assert env2.reset()[0]["desired_goal"] == second


def test_env_starts_and_goals_cover_the_box_and_never_start_solved():
    """Catches starts and goals drawn from part of the box, or episodes won at t = 0."""
    for dim, half in ((1, 5.0), (2, 1.5)):
        env = PointGoalEnv(dim=dim)
        env.reset(seed=0)
        pts = []
        for _ in range(500):
            obs, _ = env.reset()
            pts.append([obs["observation"], obs["desired_goal"]])
            assert np.linalg.norm(obs["observation"] - obs["desired_goal"]) > env.tolerance
        pts = np.array(pts)
        assert np.all(np.abs(pts) <= half) and np.abs(pts).max() > 0.95 * half


@pytest.mark.parametrize("action, message", [
    (np.array([0.1, 0.2]), "shape"),
    (np.array([[0.1]]), "shape"),
    (np.array([np.nan]), "finite"),
    (np.array([np.inf]), "finite"),
])
def test_env_rejects_bad_actions(action, message):
    """Catches actions of the wrong shape or non-finite actions silently accepted."""
    env = PointGoalEnv(dim=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_env_rejects_bad_dim():
    """Catches an env built for a task the paper does not have."""
    with pytest.raises(ValueError, match="dim"):
        PointGoalEnv(dim=3)


def test_env_compute_reward_rejects_mismatched_shapes():
    """Catches compute_reward silently broadcasting (N, 2) goals against (N, 1) ones."""
    env = PointGoalEnv(dim=2)
    with pytest.raises(ValueError, match=re.escape("must both have shape (..., 2), got (4, 2) and (4, 1)")):
        env.compute_reward(np.zeros((4, 2)), np.zeros((4, 1)), {})
    with pytest.raises(ValueError, match=re.escape("got (4, 1) and (4, 1)")):
        env.compute_terminated(np.zeros((4, 1)), np.zeros((4, 1)), {})


@pytest.mark.parametrize("kwargs, message", [
    (dict(tolerance=float("inf")), "tolerance must lie in"), (dict(tolerance=5.0), "would start solved"),
    (dict(dim=2, tolerance=1.5), re.escape("[1e-06, 1.5)")), (dict(dt=float("inf")), "dt must be a finite number"),
    (dict(dt=0.0), "dt must be a finite number"), (dict(max_steps=2.5), "max_steps must be a positive integer"),
])
def test_env_rejects_a_task_that_is_trivially_solved_or_nonsense(kwargs, message):
    """Catches --tolerance inf hanging in reset's redraw loop and --dt inf training on NaN positions."""
    with pytest.raises(ValueError, match=message):
        PointGoalEnv(**kwargs)


def test_env_reset_takes_gymnasium_options():
    """Catches a reset() without Gymnasium's options argument, or one that ignores a chosen start and goal."""
    env = PointGoalEnv(dim=2)
    obs, info = env.reset(seed=3, options={"start": [0.5, -0.5], "goal": [1.0, 1.0]})
    assert obs["observation"].tolist() == [0.5, -0.5] and obs["desired_goal"].tolist() == [1.0, 1.0]
    assert env.reset(options=None)[0]["observation"].tolist() != [0.5, -0.5]
    with pytest.raises(ValueError, match="inside Box"):
        env.reset(options={"goal": [3.0, 0.0]})
    with pytest.raises(ValueError, match="keys 'start' and/or 'goal'"):
        env.reset(options={"speed": 2})


# ----------------------------------------------------------------------------
# tooling.py
# ----------------------------------------------------------------------------
def test_atomic_write_leaves_the_old_file_or_the_new_one_and_names_it_on_failure(tmp_path):
    """Catches a failed write (a full disk) that leaves a half-written file, a temp file, or an error naming neither."""
    import errno
    import tooling

    path = tmp_path / "out.txt"
    tooling.atomic_write_text(path, "old")

    def fails(f):
        f.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left on device") as info:
        tooling.atomic_write(path, fails)
    assert info.value.filename == str(path) and info.value.errno == errno.ENOSPC
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # the usual mode of a new file, not mkstemp's 0600


# ----------------------------------------------------------------------------
# optimal.py: Q* two independent ways
# ----------------------------------------------------------------------------
def test_q_star_by_hand_in_1d():
    """Catches a closed form that miscounts the steps to the goal or mis-discounts the return."""
    env, gamma = PointGoalEnv(dim=1), 0.98
    # from s = 0 with g = 1: a = +1 moves to 0.1, then |0.1 - 1| - 0.05 = 0.85 needs 9 more steps of 0.1
    m = 9
    expected = -1 + gamma * (100 * gamma ** (m - 1) - (1 - gamma ** (m - 1)) / (1 - gamma))
    got = optimal.q_star(env, np.array([[0.0]]), np.array([[1.0]]), np.array([[1.0]]), gamma)
    assert got[0] == pytest.approx(expected, rel=1e-12)
    assert optimal.q_star(env, np.array([[0.96]]), np.array([[0.5]]), np.array([[1.0]]), gamma)[0] == 100.0
    assert optimal.min_steps(env, np.array([[0.0], [0.05], [5.0]]), np.array([[1.0], [0.0], [-5.0]])).tolist() == \
        [10, 1, 100]  # 0.95 / 0.1 -> 10; already within: still one step; across the line: 9.95 / 0.1 -> 100


@pytest.mark.parametrize("dim, n", [(1, 10), (2, 5)])
def test_q_star_closed_form_equals_value_iteration(dim, n):
    """Catches a closed form that disagrees with dynamic programming on the task's own dynamics."""
    env, gamma = PointGoalEnv(dim=dim), 0.98
    axis, V, steps, goal = optimal.value_iteration(env, n, gamma)
    mesh = np.stack(np.meshgrid(*[axis] * dim, indexing="ij"), axis=-1).reshape(-1, dim)
    goals = np.broadcast_to(goal, mesh.shape)
    assert np.array_equal(steps.reshape(-1), optimal.min_steps(env, mesh, goals))
    assert np.allclose(V.reshape(-1), optimal.value_of_steps(steps.reshape(-1), gamma), rtol=1e-12)
    rng = np.random.default_rng(dim)
    pick = rng.choice(len(mesh), 300)
    a = rng.integers(-n, n + 1, size=(300, dim)) / n  # grid actions: s' is a grid point
    s2 = optimal.next_state(env, mesh[pick], a)
    k = np.rint((s2 - axis[0]) / (axis[1] - axis[0])).astype(int)
    by_vi = np.where(env.compute_terminated(s2, goals[pick], {}), 100.0, -1 + gamma * V[tuple(k.T)])
    assert np.allclose(optimal.q_star(env, mesh[pick], a, goals[pick], gamma), by_vi, rtol=1e-12)


def test_training_records_the_critic_against_q_star_and_the_optimality_gap():
    """Catches ground-truth measures that are missing, constant, or computed on the wrong episodes."""
    hist = train(Config(dim=1, strategy="max", episodes=21, snapshot_every=10, seed=3))
    snaps = hist["q_snapshots"]
    assert snaps["episode"].tolist() == [1, 10, 20, 21]
    assert np.all(np.isfinite(snaps["critic_rms_grid"])) and np.all(np.isfinite(snaps["critic_rms_visited"]))
    assert snaps["critic_rms_grid"][-1] < snaps["critic_rms_grid"][0]  # the critic learns towards Q*
    gap = snaps["optimality_gap"][np.isfinite(snaps["optimality_gap"])]
    assert len(gap) and np.all(gap >= 0)  # never fewer steps than the minimum
    tiny = train(Config(strategy="max", **TINY), env_factory=TinyGoalEnv)  # no Q* for another env: NaN
    assert np.all(np.isnan(tiny["q_snapshots"]["critic_rms_grid"]))


# ----------------------------------------------------------------------------
# maxher.py: the DDPG losses, Eq. (4)-(6)
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("action_l2", [0.0, 0.7])
def test_actor_chain_gradient_matches_finite_differences(action_l2):
    """Catches a wrong chain rule through the critic into the actor (Eq. 6), a wrong gradient of baselines'
    action_l2 penalty, and an actor update that writes into the critic."""
    rng = np.random.default_rng(1)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    o, g = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))

    def minus_j():  # -J, plus the penalty
        a, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, a, g)[0]) + action_l2 * np.mean(a ** 2)

    loss, grads = compute_loss_pi(agent, o, g, action_l2)
    assert loss == pytest.approx(minus_j(), abs=1e-12)
    critic_before = agent.critic.params.flat.copy()
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    assert np.array_equal(agent.critic.params.flat, critic_before)
    if not action_l2:  # a penalty of 0 is no penalty, to the bit
        assert np.array_equal(grads.flat, compute_loss_pi(agent, o, g)[1].flat)


def test_critic_loss_gradient_matches_finite_differences():
    """dL/dtheta^Q of Eq. (4) from compute_loss_q; the target y is held fixed (target networks)."""
    rng = np.random.default_rng(3)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    batch = Batch(rng.normal(size=(8, 2)), rng.uniform(-1, 1, (8, 2)), np.where(rng.random(8) < 0.3, 100.0, -1.0),
                  rng.normal(size=(8, 2)), rng.normal(size=(8, 2)), (rng.random(8) < 0.3).astype(float))
    loss, analytic = compute_loss_q(agent, batch, 0.98, (-50.0, 100.0))  # fresh arrays: no out= given

    def loss_only():
        return compute_loss_q(agent, batch, 0.98, (-50.0, 100.0))[0]

    # h = 1e-3: the loss is in the thousands, so a tiny h loses small entries to rounding;
    # centred differences are exact for this piecewise-quadratic loss unless h crosses a ReLU kink.
    for name in analytic:
        assert rel_error(analytic[name], numerical_grad(loss_only, agent.critic.params[name], h=1e-3)) < 1e-6, name


def test_bellman_target_terminal_does_not_bootstrap():
    """Catches erratum 5 (bootstrapping past the goal) and a clip that is not applied."""
    agent = constant_critic_agent(7.0)
    r = np.array([100.0, -1.0, -1.0])
    done = np.array([1.0, 0.0, 0.0])
    o2, g = np.zeros((3, 1)), np.zeros((3, 1))
    y = bellman_target(agent, r, o2, g, done, 0.5, (-np.inf, np.inf))
    assert y.tolist() == [100.0, -1.0 + 0.5 * 7.0, -1.0 + 0.5 * 7.0]
    y = bellman_target(agent, r, o2, g, done, 0.5, (-2.0, 50.0))
    assert y.tolist() == [50.0, 2.5, 2.5]  # clipped to the attainable range


# ----------------------------------------------------------------------------
# maxher.py: goal strategies on hand-made episodes
# ----------------------------------------------------------------------------
def hand_episode(positions=(0.0, 1.0, 2.0, 3.0), goal=10.0):
    """A 1D episode visiting ``positions`` (T = len - 1 transitions, each +1 step)."""
    p = np.array(positions)[:, None]
    return Episode(obs=p.copy(), ag=p.copy(), actions=np.diff(p, axis=0), goal=np.array([goal]))


def hand_env():
    return PointGoalEnv(dim=1, dt=1.0, tolerance=0.25)


def relabel(strategy, ep, rng=0, k=4, seen=None, agent=None, bounds=(-np.inf, np.inf), gamma=0.98, alpha=1.0):
    ctx = RelabelContext(rng=np.random.default_rng(rng), k=k, agent=agent, env=hand_env(), gamma=gamma,
                         bounds=bounds, seen=seen, alpha=alpha)
    t, goals = STRATEGIES[strategy](ep, ctx)
    return t, goals, relabelled_transitions(ep, t, goals, hand_env())


def test_registry_lists_every_strategy_of_the_paper_then_the_variants():
    """Catches a strategy missing from the one registry that the CLI reads its choices from."""
    assert list(STRATEGIES) == ["none", "final", "future", "episode", "random", "max",
                                "max-soft", "max-future", "future+max"]


def test_none_adds_nothing():
    """Catches no-HER adding relabelled transitions."""
    t, goals, (o, a, r, o2, g, done) = relabel("none", hand_episode())
    assert len(t) == 0 and len(r) == 0 and goals.shape == (0, 1)


def test_final_uses_the_last_achieved_state():
    """Catches `final` using the desired goal or s_T-1, and a reward or done flag not recomputed."""
    t, goals, (o, a, r, o2, g, done) = relabel("final", hand_episode())
    assert t.tolist() == [0, 1, 2]
    assert goals[:, 0].tolist() == [3.0, 3.0, 3.0]
    # transitions reach 1, 2, 3: only the last one reaches the goal 3
    assert r.tolist() == [-1.0, -1.0, 100.0]
    assert done.tolist() == [0.0, 0.0, 1.0]
    assert o[:, 0].tolist() == [0.0, 1.0, 2.0] and o2[:, 0].tolist() == [1.0, 2.0, 3.0]


def test_future_never_looks_backwards_and_covers_every_later_state():
    """Catches `future` drawing a state from before the transition, or never drawing some later ones."""
    ep = hand_episode()
    seen_pairs = set()
    for seed in range(30):
        t, goals, (o, a, r, o2, g, done) = relabel("future", ep, rng=seed, k=4)
        assert len(t) == 3 * 4 and np.bincount(t).tolist() == [4, 4, 4]
        for ti, gi, ri, di in zip(t, goals[:, 0], r, done):
            assert gi in ep.ag[ti + 1:, 0]  # achieved at or after s_{t+1}
            assert (ri, di) == ((100.0, 1.0) if gi == ep.ag[ti + 1, 0] else (-1.0, 0.0))
            seen_pairs.add((int(ti), float(gi)))
    assert seen_pairs == {(0, 1.0), (0, 2.0), (0, 3.0), (1, 2.0), (1, 3.0), (2, 3.0)}


def test_episode_draws_from_the_whole_episode():
    """Catches `episode` restricted to future states, or unable to draw some achieved state."""
    ep = hand_episode()  # ag = 0, 1, 2, 3
    pairs = set()
    for seed in range(30):
        t, goals, (_, _, r, _, _, done) = relabel("episode", ep, rng=seed, k=4)
        assert np.bincount(t).tolist() == [4, 4, 4] and set(goals[:, 0]) <= {1.0, 2.0, 3.0}
        assert np.array_equal(done == 1.0, goals[:, 0] == ep.ag[t + 1, 0])
        pairs |= {(int(ti), float(gi)) for ti, gi in zip(t, goals[:, 0])}
    assert (2, 1.0) in pairs  # unlike future, a state reached before the transition
    assert len(pairs) == 9  # every (transition, achieved state) pair


def test_random_only_uses_states_already_seen():
    """Catches `random` inventing goals nobody achieved, or rewards not recomputed for them."""
    seen = np.array([[7.0], [2.0]])
    t, goals, (_, _, r, _, _, done) = relabel("random", hand_episode(), seen=seen, k=3)
    assert set(goals[:, 0]) <= {7.0, 2.0} and len(t) == 9
    # goal 2 is reached by transition 1 only
    for ti, gi, ri, di in zip(t, goals[:, 0], r, done):
        assert (ri, di) == ((100.0, 1.0) if (ti, gi) == (1, 2.0) else (-1.0, 0.0))


@pytest.mark.parametrize("c, expected_delta, expected_goal", [
    # Q = Q' = 0, gamma 0.5.  A transition that reaches the candidate: y = 100, error 100^2;
    # any other: y = -1 + 0.5 * 0 = -1, error 1.  Candidates ag[1..3] = 1, 1, 3;
    # goal 1 is reached twice (t = 0, 1), goal 3 once (t = 2).
    (0.0, [2 * 100.0 ** 2 + 1, 2 * 100.0 ** 2 + 1, 100.0 ** 2 + 2], 1.0),
    # Q = Q' = 200: reached y = 100, error 100^2; other y = -1 + 100 = 99, error 101^2.
    (200.0, [2 * 100.0 ** 2 + 101.0 ** 2] * 2 + [100.0 ** 2 + 2 * 101.0 ** 2], 3.0),
])
def test_max_her_on_a_critic_with_a_known_landscape(c, expected_delta, expected_goal):
    """Catches Max HER scoring with the wrong sign, summing the wrong axis, or not recomputing r^ and done^."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(c)
    g_new, delta = max_her_scores(ep, agent, hand_env(), 0.5, (-np.inf, np.inf))
    assert delta == pytest.approx(expected_delta, rel=1e-12)
    assert g_new[0] == expected_goal
    t, goals, (_, _, r, _, _, done) = relabel("max", ep, agent=agent, gamma=0.5)
    assert t.tolist() == [0, 1, 2] and goals[:, 0].tolist() == [expected_goal] * 3
    assert done.tolist() == ([1.0, 1.0, 0.0] if expected_goal == 1.0 else [0.0, 0.0, 1.0])


def goal_frequencies(strategy, ep, agent, alpha, k=3000, seed=0):
    t, goals, _ = relabel(strategy, ep, rng=seed, k=k, agent=agent, gamma=0.5, alpha=alpha)
    values, counts = np.unique(goals[:, 0], return_counts=True)
    return dict(zip(values.tolist(), (counts / len(t)).tolist())), t


@pytest.mark.parametrize("alpha, expected", [
    # delta = [20001, 20001, 10002] for candidates ag[1..3] = 1, 1, 3 (worked out above, Q = 0)
    (0.0, {1.0: 2 / 3, 3.0: 1 / 3}),  # alpha = 0: uniform over the candidates, as `episode`
    (1.0, {1.0: 40002 / 50004, 3.0: 10002 / 50004}),  # proportional to delta
    (200.0, {1.0: 1.0}),  # alpha large: every draw is Max HER's goal
])
def test_max_soft_samples_goals_by_delta_to_the_alpha(alpha, expected):
    """Catches max-soft's probabilities not being delta^alpha normalised (alpha = 0, 1 and large)."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(0.0)
    freq, t = goal_frequencies("max-soft", ep, agent, alpha)
    assert np.bincount(t).tolist() == [3000] * 3
    assert set(freq) == set(expected)
    for goal, p in expected.items():
        assert freq[goal] == pytest.approx(p, abs=0.015)


@pytest.mark.parametrize("c, expected_goals", [
    # Q = Q' = 0, gamma 0.5: reaching the goal costs error 100^2, missing it 1, so each
    # transition keeps the candidate it reaches itself, ag[t+1], whenever it was drawn.
    (0.0, [1.0, 2.0, 3.0]),
    # Q = Q' = 200: reaching costs 100^2, missing 101^2, so each keeps a *later* state that it
    # misses; the last transition has only ag[3] to choose from.
    (200.0, [3.0, 3.0, 3.0]),
])
def test_max_future_keeps_the_largest_error_among_future_candidates(c, expected_goals):
    """Catches max-future keeping the smallest error, or a candidate from the past."""
    ep = hand_episode()  # 0, 1, 2, 3
    t, goals, (_, _, r, _, _, done) = relabel("max-future", ep, rng=0, k=8, agent=constant_critic_agent(c),
                                              gamma=0.5)
    assert t.tolist() == [0, 1, 2]
    assert goals[:, 0].tolist() == expected_goals
    assert done.tolist() == [float(gi == ep.ag[ti + 1, 0]) for ti, gi in zip(t, goals[:, 0])]


def test_future_plus_max_is_future_then_the_max_goal():
    """Catches future+max dropping either of its two parts."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(0.0)
    t, goals, _ = relabel("future+max", ep, rng=3, k=4, agent=agent, gamma=0.5)
    t_future, goals_future, _ = relabel("future", ep, rng=3, k=4)
    assert np.array_equal(t[:12], t_future) and np.array_equal(goals[:12], goals_future)
    assert t[12:].tolist() == [0, 1, 2] and goals[12:, 0].tolist() == [1.0, 1.0, 1.0]


def test_max_her_batched_scores_equal_a_plain_double_loop():
    """Catches a batched Eq. (9)-(10) that pairs candidates with the wrong transitions (the independent double loop)."""
    rng = np.random.default_rng(4)
    env = PointGoalEnv(dim=2)
    agent = Agent(2, 2, 2, Config(dim=2).resolved(), rng)
    for net in (agent.actor_targ, agent.critic_targ):  # targets differ from the online nets
        net.params.flat += rng.normal(scale=0.3, size=net.params.flat.shape)
    T = 12
    pos = np.cumsum(rng.uniform(-0.1, 0.1, size=(T + 1, 2)), axis=0)
    pos[7] = pos[3] + 0.01  # some candidates reach other transitions' goals
    ep = Episode(pos, pos.copy(), rng.uniform(-1, 1, size=(T, 2)), np.array([1.0, 1.0]))
    gamma, bounds = 0.9, (-10.0, 100.0)
    g_new, delta = max_her_scores(ep, agent, env, gamma, bounds)
    loop = np.zeros(T)
    for i in range(T):
        g_hat = ep.ag[i + 1]
        for t in range(T):
            o, a, o2 = ep.obs[t][None], ep.actions[t][None], ep.obs[t + 1][None]
            r = env.compute_reward(ep.ag[t + 1], g_hat, {})
            d = float(env.compute_terminated(ep.ag[t + 1], g_hat, {}))
            a2 = policy(agent.actor_targ, o2, g_hat[None])[0]
            q2 = q_value(agent.critic_targ, o2, a2, g_hat[None])[0][0]
            y = np.clip(r + gamma * (1 - d) * q2, *bounds)
            q = q_value(agent.critic, o, a, g_hat[None])[0][0]
            loop[i] += (q - y) ** 2
    assert delta == pytest.approx(loop, rel=1e-10)
    assert np.array_equal(g_new, ep.ag[1 + np.argmax(loop)])
    assert np.ptp(delta) > 0  # a landscape, not a constant


# ----------------------------------------------------------------------------
# maxher.py: Algorithm 1, the training loop, and what it records
# ----------------------------------------------------------------------------
class TinyGoalEnv:
    """A goal env unlike PointGoalEnv: the observation (position, time left) is not the goal.

    Reward 0 within 0.1 of the goal (terminal), else -1; 6 steps of 0.25 * action.
    """

    def __init__(self, nan_reward_at=None):
        self.observation_space = {"observation": Box([-1.0, 0.0], [1.0, 1.0]),
                                  "achieved_goal": Box([-1.0], [1.0]), "desired_goal": Box([-1.0], [1.0])}
        self.action_space = Box([-1.0], [1.0])
        self.reward_range = (-1.0, 0.0)
        self.nan_reward_at = nan_reward_at  # (episode, step) that returns a NaN reward
        self.episodes = 0
        self.rng = None

    def reset(self, seed=None):
        if seed is not None or self.rng is None:
            self.rng = np.random.default_rng(seed)
        self.pos, self.goal, self.t = self.rng.uniform(-1, 1), self.rng.uniform(-1, 1), 0
        self.episodes += 1
        return self._obs(), {}

    def _obs(self):
        return {"observation": np.array([self.pos, 1 - self.t / 6]), "achieved_goal": np.array([self.pos]),
                "desired_goal": np.array([self.goal])}

    def step(self, a):
        self.pos = float(np.clip(self.pos + 0.25 * np.clip(a[0], -1, 1), -1, 1))
        self.t += 1
        obs = self._obs()
        terminated = bool(self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {}))
        r = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        if (self.episodes, self.t) == self.nan_reward_at:
            r = np.nan
        return obs, r, terminated, self.t >= 6 and not terminated, {"is_success": terminated}

    def compute_terminated(self, ag, g, info):
        return np.abs(np.asarray(ag)[..., 0] - np.asarray(g)[..., 0]) <= 0.1

    def compute_reward(self, ag, g, info):
        return np.where(self.compute_terminated(ag, g, info), 0.0, -1.0)


TINY = dict(hidden=5, episodes=6, batch_size=8, n_eval=2, snapshot_every=2)


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_train_runs_every_strategy_on_a_duck_typed_env(strategy):
    """Catches a strategy or a training loop that assumes the observation is the goal."""
    hist = train(Config(strategy=strategy, **TINY), env_factory=TinyGoalEnv)
    assert hist["diverged"] is None
    assert len(hist["episode"]) == 6
    for key in ("train_return", "eval_success", "critic_loss", "epsilon", "wall_time"):
        assert hist[key].shape == (6,)
    assert np.all(np.isfinite(hist["critic_loss"][2:]))
    assert hist["q_snapshots"]["episode"].tolist() == [1, 2, 4, 6]
    # The last evaluation, redone outside train(): the final actor on the last episode's seeds.
    eval_rng = maxher.RunGenerators.from_seed(0).eval
    for _ in range(6):
        seeds = eval_rng.integers(2 ** 63, size=2)
    again = maxher.evaluate(hist["agent"].actor, [TinyGoalEnv(), TinyGoalEnv()], seeds)
    assert hist["eval_success"][-1] == again["success"].mean()
    assert hist["eval_return"][-1] == again["return"].mean()
    assert (strategy == "none") == bool(np.all(np.isnan(hist["relabel_success"])))


def test_time_limit_is_not_terminal_but_reaching_the_goal_is(monkeypatch):
    """Spy on what train stores: the done flag of every real transition."""
    stored = []
    original = maxher.ReplayBuffer.add

    def spy(self, batch):
        if len(batch.r) == 1:  # a real transition (relabelled ones come as a batch)
            stored.append((float(batch.r[0]), float(batch.done[0])))
        return original(self, batch)

    monkeypatch.setattr(maxher.ReplayBuffer, "add", spy)
    hist = train(Config(strategy="none", **{**TINY, "episodes": 40}), env_factory=TinyGoalEnv)
    lengths = hist["train_length"].astype(int)
    ends = np.cumsum(lengths) - 1
    assert all(d == (1.0 if r == 0.0 else 0.0) for r, d in stored)  # done exactly when reached
    truncated = [e for e, s in zip(ends, hist["train_success"]) if not s]
    assert truncated and all(stored[e][1] == 0.0 for e in truncated)
    assert any(hist["train_success"])
    assert all(lengths[~hist["train_success"].astype(bool)] == 6)


def test_epsilon_decays_per_step_or_per_episode():
    """Catches an epsilon schedule other than the configured one (erratum 4)."""
    per_step = train(Config(strategy="none", eps_schedule="step", **TINY), env_factory=TinyGoalEnv)
    steps = np.cumsum(per_step["train_length"])
    assert per_step["epsilon"] == pytest.approx(np.maximum(0.05, 0.999 ** steps), rel=1e-12)
    per_episode = train(Config(strategy="none", eps_schedule="episode", eps_decay=0.5, **TINY),
                        env_factory=TinyGoalEnv)
    assert per_episode["epsilon"].tolist() == [0.5, 0.25, 0.125, 0.0625, 0.05, 0.05]


def test_same_seed_same_numbers_bit_for_bit():
    """Catches hidden global randomness: the same seed must give the same numbers, another seed others."""
    def numbers(seed, strategy="max"):
        h = train(Config(strategy=strategy, seed=seed, **TINY), env_factory=TinyGoalEnv)
        keys = [k for k, v in h.items() if isinstance(v, np.ndarray) and k != "wall_time"]
        return {k: h[k] for k in keys}, h["agent"].critic.params.flat, h["q_snapshots"]["q"]

    a, b, c = numbers(3), numbers(3), numbers(4)
    for k in a[0]:
        assert np.array_equal(a[0][k], b[0][k], equal_nan=True), k
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[1], c[1])


def test_paper_task_is_reproducible_and_parallel_runs_match_sequential():
    """Catches results that depend on the number of worker processes."""
    cfgs = [Config(dim=d, strategy=s, episodes=3, seed=1) for d in (1, 2) for s in ("future", "max")]
    seq = run_many(cfgs, jobs=1)
    par = run_many(cfgs, jobs=2)
    for h1, h2 in zip(seq, par):
        assert h1["config"] == h2["config"]
        for k in ("train_return", "eval_return", "critic_loss", "epsilon"):
            assert np.array_equal(h1[k], h2[k], equal_nan=True)
        assert np.array_equal(h1["agent"].actor.params.flat, h2["agent"].actor.params.flat)


def test_non_finite_loss_stops_with_where_it_happened():
    """Catches a diverged run that goes on training on NaNs or loses the episodes before it."""
    hist = train(Config(strategy="future", **{**TINY, "batch_size": 1, "episodes": 50}),
                 env_factory=lambda: TinyGoalEnv(nan_reward_at=(3, 2)))
    assert hist["diverged"].startswith("non-finite loss at episode ")
    assert "step" in hist["diverged"]
    n = len(hist["episode"])
    assert 2 <= n < 50  # the episodes before the one that diverged are kept
    assert all(len(hist[k]) == n for k in ("train_return", "eval_success", "critic_loss"))


def test_first_reach_and_trailing_mean_by_hand():
    """Catches off-by-one episode counts in 'episodes to 90%' and the last-10 average."""
    assert first_reach([0.1, 0.95, 0.3, 1.0]) == 2
    assert first_reach([0.1, 0.2]) is None
    m = trailing_mean([1, 0, 1, 1], window=2)
    assert np.isnan(m[0]) and m[1:].tolist() == [0.5, 0.5, 1.0]


def test_sustained_success_by_hand():
    """Catches a 'sustained' measure that counts a run that reaches 90% once and falls back."""
    assert maxher.sustained_from([0.1, 0.95, 0.3, 0.9, 1.0]) == 4
    assert maxher.sustained_from([0.95, 0.3]) is None
    assert maxher.sustained_from([1.0, 1.0]) == 1
    assert maxher.sustained_from([np.nan, 1.0]) == 2


def test_relabel_stats_by_hand():
    """Catches wrong relabelling statistics (success share, time in episode, distance, spread)."""
    ep = hand_episode()  # ag = 0, 1, 2, 3; true goal 10
    goals = np.array([[3.0], [2.0], [7.0]])  # ag[3], ag[2], and one from elsewhere
    done = np.array([0.0, 1.0, 0.0])
    success, when, distance, spread = relabel_stats(ep, goals, done)
    assert success == pytest.approx(1 / 3)
    assert when == pytest.approx((3 / 3 + 2 / 3) / 2)  # the goal from elsewhere is left out
    assert distance == pytest.approx((7 + 8 + 3) / 3)
    assert spread == pytest.approx(np.sqrt(((3 - 4) ** 2 + (2 - 4) ** 2 + (7 - 4) ** 2) / 3))  # mean goal 4
    assert relabel_stats(ep, np.full((3, 1), 3.0), done)[3] == 0.0  # one goal for the whole episode
    assert np.all(np.isnan(relabel_stats(ep, goals[:0], done[:0])))


def test_config_rejects_invalid_values():
    """Catches a Config that accepts a value training cannot use."""
    for bad, message in ((dict(dim=3), "dim must be 1 or 2"), (dict(strategy="maxx"), "strategy must be one of"),
                         (dict(episodes=0), "episodes must be positive"), (dict(gamma=1.0), "gamma must lie in"),
                         (dict(eps_schedule="hour"), "eps_schedule must be"),
                         (dict(batch_size=10, buffer_size=5), "buffer_size must be at least batch_size")):
        with pytest.raises(ValueError, match=message):
            Config(**bad)
    assert Config(dim=2).resolved().hidden == 20 and Config(dim=1).resolved().hidden == 4


@pytest.mark.parametrize("field, value, message", [
    ("clip_target", "no", "clip_target must be True or False"), ("clip_target", 1, "clip_target must be True or False"),
    ("seed", 1.5, "seed must be an integer"), ("seed", -1, "seed must be non-negative"),
    ("episodes", 2.0, "episodes must be an integer"), ("k", True, "k must be an integer"),
    ("gamma", True, "gamma must be a finite number"), ("lr_actor", float("nan"), "lr_actor must be a finite number"),
    ("dt", float("inf"), "dt must be a finite number"), ("tolerance", 5.0, "most episodes would start solved"),
    ("strategy", 3, "strategy must be a string"), ("dim", 2.0, "dim must be an integer"),
])
def test_config_checks_types_as_well_as_ranges(field, value, message):
    """Catches Config(clip_target='no') clipping anyway, and float or negative counts failing later inside NumPy."""
    with pytest.raises(ValueError, match=re.escape(message)):
        Config(**{field: value})


def test_config_keeps_numpy_scalars_as_python_numbers():
    """Catches a seed given as np.int64 that later breaks writing config.json."""
    cfg = Config(seed=np.int64(3), gamma=np.float64(0.5))
    assert type(cfg.seed) is int and type(cfg.gamma) is float
    json.dumps(dataclasses.asdict(cfg))


# -- the env contract, checked before training ---------------------------------
class BrokenRewardEnv(TinyGoalEnv):
    """compute_reward is not vectorised: one number for the whole batch."""

    def compute_reward(self, ag, g, info):
        return float(np.sum(super().compute_reward(ag, g, info)))


class WideActionEnv(TinyGoalEnv):
    def __init__(self):
        super().__init__()
        self.action_space = Box([-2.0], [2.0])


def test_train_checks_the_env_contract_up_front():
    """Catches a custom env's wrong shapes failing deep inside NumPy (after building Max HER's 10^8-row batch)."""
    with pytest.raises(ValueError, match=re.escape("compute_reward(achieved_goal, desired_goal, info) on (3, 1) "
                                                   "goals must return shape (3,), got ()")):
        train(Config(strategy="max", **TINY), env_factory=BrokenRewardEnv)
    with pytest.raises(ValueError, match=re.escape("action_space must be a 1-D box [-1, 1]")):
        train(Config(**TINY), env_factory=WideActionEnv)
    env = TinyGoalEnv()
    env.observation_space = {"observation": env.observation_space["observation"]}
    with pytest.raises(ValueError, match="observation_space must map 'observation', 'achieved_goal'"):
        maxher.check_env(env)
    assert maxher.check_env(TinyGoalEnv()) == (2, 1, 1)


def test_memory_is_estimated_before_anything_is_allocated():
    """Catches a run that cannot fit (Max HER's T x T batch, the buffer) starting anyway and dying of MemoryError."""
    parts = maxher.memory_estimate(Config(dim=2, strategy="future", buffer_size=10 ** 12), (2, 2, 2), 100)
    assert parts["replay buffer"] > 10 ** 13
    with pytest.raises(ValueError, match=r"needs about \d+(\.\d+)? TB of memory \(replay buffer \d+(\.\d+)? TB"):
        maxher.check_memory(parts)
    maze = maxher.memory_estimate(Config(env="PointMaze_UMaze-v3", strategy="max"), (4, 2, 2), 300)
    long = maxher.memory_estimate(Config(dim=2, strategy="max", max_steps=10 ** 5), (2, 2, 2), 10 ** 5)
    assert maze["Max HER's T x T batch"] < 2 ** 28 > long["Max HER's T x T batch"]  # scored in batches of MAX_HER_ROWS
    small = maxher.memory_estimate(Config(dim=1, strategy="future"), (1, 1, 1), 100)
    assert "Max HER's T x T batch" not in small and 10 ** 6 < sum(small.values()) < 10 ** 9
    maxher.check_memory(small)  # a default run fits


def test_workers_never_outnumber_runs_or_cores(monkeypatch):
    """Catches --jobs 100000 --seeds 2 forking thousands of processes."""
    assert maxher.workers_for(100_000, 2) == min(2, os.cpu_count())
    assert maxher.workers_for(6, 100) == min(6, os.cpu_count()) and maxher.workers_for(3, 1) == 1
    seen = []

    class Pool(maxher.ProcessPoolExecutor):
        def __init__(self, max_workers, **kwargs):
            seen.append(max_workers)
            super().__init__(max_workers=max_workers, **kwargs)

    monkeypatch.setattr(maxher, "ProcessPoolExecutor", Pool)
    run_many([Config(episodes=1, n_eval=0, seed=s) for s in range(2)], jobs=6)
    assert seen == [2]


def test_plot_and_table_keep_every_seed_and_mark_the_diverged_ones():
    """Catches a run diverged in episode 1 crashing plot_curves, and one short seed cutting every curve short."""
    def fake(n, diverged=None):
        h = {panel[0]: np.linspace(0, 1, n) for panel in maxher.PANELS}
        h.update(episode=np.arange(1, n + 1), eval_success=np.full(n, 1.0), train_success=np.full(n, 1.0),
                 config={"strategy": "future"}, diverged=diverged, interrupted=False,
                 episodes_to_90_eval=1 if n else None, episodes_to_90_train=None,
                 episodes_to_sustained_90_eval=1 if n else None)
        return h

    groups = {"future": [fake(20), fake(5, "non-finite loss"), fake(0, "non-finite loss")]}
    fig = maxher.plot_curves(groups, dim=2)
    titles = [ax.get_title() for ax in fig.axes]
    assert "Fig. 1" not in titles[0] and "not in the paper" in titles[0] and "Fig. 3" in titles[2]
    (line,) = [ln for ln in fig.axes[0].lines if ln.get_label().startswith("future")]
    assert len(line.get_xdata()) == 20  # the longest run, not the shortest
    assert "2 diverged" in line.get_label()
    assert "3 (2 diverged)" in maxher.summary_table(groups)


# -- Gymnasium's goal-env API, without Gymnasium -------------------------------
class GymLikeBox:
    """A faithful copy of what train() may touch on gymnasium.spaces.Box: float32 bounds, and a
    sample(mask=None, probability=None) that uses the space's own RNG and rejects a Generator."""

    def __init__(self, low, high, shape):
        self.shape, self.dtype = shape, np.dtype(np.float32)
        self.low, self.high = np.full(shape, low, np.float32), np.full(shape, high, np.float32)
        self.np_random = np.random.default_rng()
        self.samples = 0

    def sample(self, mask=None, probability=None):
        if mask is not None:
            raise RuntimeError(f"Box.sample cannot be provided a mask, actual value: {mask}")
        self.samples += 1
        return self.np_random.uniform(self.low, self.high).astype(np.float32)


class GymLikeMaze:
    """A PointMaze-like goal env with Gymnasium's API: observation (position, velocity) is not the goal,
    float32 spaces, reward 1.0 on success else 0.0, success does *not* terminate (continuing_task),
    info["is_success"] as a float, reset(*, seed=None, options=None), compute_truncated, and the
    time limit in spec.max_episode_steps (Gymnasium's TimeLimit).  No reward_range (Gymnasium 1.x)."""

    spec = type("Spec", (), {"max_episode_steps": 12})()

    def __init__(self):
        box = GymLikeBox(-1.0, 1.0, (2,))
        self.observation_space = {"observation": GymLikeBox(-np.inf, np.inf, (4,)), "achieved_goal": box,
                                  "desired_goal": box}
        self.action_space = GymLikeBox(-1.0, 1.0, (2,))
        self.np_random = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        self.pos, self.vel = self.np_random.uniform(-1, 1, 2), np.zeros(2)
        self.goal, self.t = self.np_random.uniform(-1, 1, 2), 0
        return self._obs(), {"is_success": 0.0}

    def _obs(self):
        return {"observation": np.concatenate([self.pos, self.vel]).astype(np.float32),
                "achieved_goal": self.pos.astype(np.float32), "desired_goal": self.goal.astype(np.float32)}

    def step(self, action):
        assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
        self.vel = 0.8 * self.vel + 0.2 * np.asarray(action)
        self.pos = np.clip(self.pos + 0.5 * self.vel, -1, 1)
        self.t += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        terminated = bool(self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {}))
        return obs, reward, terminated, self.t >= self.spec.max_episode_steps, {"is_success": float(reward)}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return (np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1) <= 0.3).astype(np.float64)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)  # continuing task: never terminal

    def compute_truncated(self, achieved_goal, desired_goal, info):
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_gymnasium_style_goal_env_trains_as_it_is(strategy):
    """Catches train() calling action_space.sample(rng) (Gymnasium's takes a mask), needing reset() without
    options, or assuming float64 spaces, a terminal success, or a reward_range."""
    envs = []

    def make():
        envs.append(GymLikeMaze())
        return envs[-1]

    hist = train(Config(strategy=strategy, hidden=8, episodes=4, batch_size=8, n_eval=1, snapshot_every=0),
                 env_factory=make)
    assert hist["diverged"] is None and len(hist["episode"]) == 4
    assert hist["train_length"].tolist() == [12] * 4  # success never ends a continuing task
    assert all(e.action_space.samples == 0 for e in envs)  # exploration drew from the run's own Generator
    assert hist["agent"].critic.sizes == [4 + 2 + 2, 8, 1]
    again = train(Config(strategy=strategy, hidden=8, episodes=4, batch_size=8, n_eval=1, snapshot_every=0),
                  env_factory=GymLikeMaze)
    assert np.array_equal(hist["critic_loss"], again["critic_loss"], equal_nan=True)


def test_a_real_gymnasium_goal_env_trains_when_gymnasium_is_installed():
    """The same as above on a real gymnasium.Env with real gymnasium.spaces (skipped without Gymnasium,
    which is not a dependency: the stand-in above copies the parts of its API that train() touches)."""
    gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (optional)")

    class RealMaze(GymLikeMaze, gym.Env):
        def __init__(self):
            box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (4,)),
                                                      "achieved_goal": box, "desired_goal": box})
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed=None, options=None):
            gym.Env.reset(self, seed=seed)
            return GymLikeMaze.reset(self, seed=None)

    hist = train(Config(strategy="max", hidden=8, episodes=3, batch_size=8, n_eval=1), env_factory=RealMaze)
    assert hist["train_length"].tolist() == [12] * 3 and hist["diverged"] is None


# ----------------------------------------------------------------------------
# maxher.py: the command line
# -- PointMaze through gymgoal.py, without MuJoCo: a stand-in with Gymnasium-Robotics' quirks --------
class StandInPointMaze(GymLikeMaze):
    """What gymgoal.GoalEnvAdapter must cope with in Gymnasium-Robotics' PointMaze (maze_v4.py): a
    compute_terminated that returns *one* bool for a whole batch (False for a continuing task, else
    whether the *batch's* norm is within the radius), info["success"] (not "is_success"), no
    reward_range, continuing_task, reward_type, and a maze with maze_map and cell_rowcol_to_xy."""

    def __init__(self, continuing_task=True, max_episode_steps=12):
        super().__init__()
        self.continuing_task, self.reward_type = continuing_task, "sparse"
        self.spec = type("Spec", (), {"max_episode_steps": max_episode_steps})()
        self.maze = type("Maze", (), {"maze_map": [[1, 1, 1], [1, 0, 1], [1, 1, 1]], "maze_size_scaling": 1.0,
                                      "cell_rowcol_to_xy": staticmethod(lambda rc: np.array([rc[1] - 1.0, 1.0 - rc[0]]))})()

    @property
    def unwrapped(self):
        return self

    def reset(self, *, seed=None, options=None):
        obs, _ = super().reset(seed=seed, options=options)
        return obs, {"success": False}

    def step(self, action):
        obs, reward, _, truncated, _ = super().step(action)
        terminated = self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {})
        return obs, reward, terminated, truncated or self.t >= self.spec.max_episode_steps, {"success": reward == 1.0}

    def compute_terminated(self, achieved_goal, desired_goal, info):
        if self.continuing_task:
            return False
        return bool(np.linalg.norm(np.asarray(achieved_goal) - desired_goal) <= 0.3)


def adapted_stand_in(continuing=True):
    """The stand-in maze as gymgoal.make returns a sparse PointMaze: adapted, reward range (0, 1)."""
    return gymgoal.GoalEnvAdapter(StandInPointMaze(continuing_task=continuing), (0.0, 1.0))


def test_adapter_vectorises_compute_terminated_and_reads_success():
    """Catches a batch of relabelled goals all getting one terminal flag (PointMaze's compute_terminated
    is not vectorised), and success never being seen because PointMaze calls it info["success"]."""
    ag = np.array([[0.0, 0.0], [0.5, 0.0], [0.1, 0.1]])
    g = np.zeros((3, 2))
    episodic = adapted_stand_in(continuing=False)
    assert episodic.compute_terminated(ag, g, {}).tolist() == [True, False, True]  # row by row
    assert episodic.compute_reward(ag, g, {}).tolist() == [1.0, 0.0, 1.0]
    continuing = adapted_stand_in()
    assert continuing.compute_terminated(ag, g, {}).tolist() == [False] * 3 and continuing.continuing
    assert not episodic.continuing and continuing.max_steps == 12
    assert maxher.check_env(continuing) == (4, 2, 2)
    obs, info = continuing.reset(seed=0)
    continuing.env.goal = obs["achieved_goal"].astype(np.float64)  # put the goal under the robot
    assert continuing.step(np.zeros(2))[4]["is_success"] is True
    centres, size = continuing.walls()
    assert size == 1.0 and len(centres) == 8 and [0.0, 0.0] not in centres.tolist()  # the open centre cell


def test_target_bounds_for_continuing_and_terminal_tasks_by_hand():
    """Catches a continuing 0/1 task clipped to [0, 1] (its returns reach 1 / (1 - gamma) = 50), the paper's
    task losing its tight clip at +100, or a clip invented for an env with no declared reward range."""
    cfg = Config(gamma=0.98)
    assert maxher.target_bounds(cfg, (0.0, 1.0), continuing=True) == pytest.approx((0.0, 50.0))
    assert maxher.target_bounds(cfg, (0.0, 1.0), continuing=False) == (0.0, 1.0)
    assert maxher.target_bounds(cfg, (-1.0, 100.0)) == pytest.approx((-50.0, 100.0))
    assert maxher.target_bounds(cfg, None, continuing=True) == (-np.inf, np.inf)
    assert maxher.target_bounds(Config(clip_target=False), (0.0, 1.0), True) == (-np.inf, np.inf)


def test_make_passes_the_maze_options_and_derives_the_reward_range(monkeypatch):
    """Catches --continuing or --max-steps not reaching gymnasium.make, a dense-reward maze clipped as if
    sparse, or an unknown id raising something other than a ValueError (the CLI's one line)."""
    made = []

    class FakeGymnasium:
        class error:
            class Error(Exception):
                pass

        @classmethod
        def make(cls, env_id, **kwargs):
            if "Nope" in env_id:
                raise cls.error.Error(f"Environment `{env_id}` doesn't exist.")
            made.append((env_id, kwargs))
            env = StandInPointMaze(continuing_task=kwargs.get("continuing_task", False))
            env.reward_type = "dense" if "Dense" in env_id else "sparse"
            return env

    monkeypatch.setattr(gymgoal, "_import_robotics", lambda env_id: FakeGymnasium)
    env = gymgoal.make("PointMaze_UMaze-v3", max_steps=50, continuing=False)
    assert made[-1] == ("PointMaze_UMaze-v3", {"continuing_task": False, "max_episode_steps": 50})
    assert env.reward_range == (0.0, 1.0) and not env.continuing
    assert gymgoal.make("PointMaze_UMazeDense-v3").reward_range is None
    assert made[-1][1] == {"continuing_task": True}  # the env's own time limit
    assert gymgoal.make("FetchReach-v4").reward_range is None and made[-1][1] == {}
    with pytest.raises(ValueError, match="env 'PointMaze_Nope-v3': Environment `PointMaze_Nope-v3` doesn't exist"):
        gymgoal.make("PointMaze_Nope-v3")


def test_missing_extras_are_one_line_saying_what_to_install():
    """Catches `--env PointMaze_UMaze-v3` without Gymnasium-Robotics ending in an ImportError traceback."""
    code = ("import sys; sys.modules['gymnasium_robotics'] = None; sys.argv[0] = 'maxher.py'; import maxher; "
            "sys.exit(maxher.main(['--env', 'PointMaze_UMaze-v3', '--episodes', '1']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=HERE)
    assert_one_line_error(proc, "env PointMaze_UMaze-v3 needs the optional extras: pip install -r requirements-extra.txt")
    assert (HERE / "requirements-extra.txt").read_text().count("==") == 3  # gymnasium, -robotics, mujoco pinned


@pytest.mark.parametrize("continuing", [True, False])
def test_maze_stand_in_trains_with_the_right_terminal_flags(continuing):
    """Catches a continuing task storing terminal transitions (its Bellman targets would stop bootstrapping
    at a reached goal it never leaves) or an episodic maze losing them; and success read from info."""
    hist = train(Config(strategy="final", hidden=8, depth=2, episodes=30, batch_size=8, n_eval=2, seed=3),
                 env_factory=lambda: adapted_stand_in(continuing))
    assert hist["diverged"] is None and hist["agent"].critic.sizes == [8, 8, 8, 1]
    if continuing:  # final's goal is reached by the last transition, but that is never terminal
        assert hist["train_length"].tolist() == [12] * 30 and np.all(hist["relabel_success"] == 0)
    else:
        assert np.all(hist["relabel_success"] > 0) and np.all(hist["train_length"] <= 12)
    lucky = hist["train_success"].astype(bool)
    assert lucky.any() and np.all(hist["train_return"][lucky] > 0)  # success comes from info["success"]


def test_eval_every_k_evaluates_the_first_every_kth_and_last_episode(monkeypatch):
    """Catches evaluations on the wrong episodes, or a curve with holes between them."""
    calls = []
    real = maxher.evaluate

    def counting(actor, envs, seeds, record=False):
        calls.append(len(calls))
        return real(actor, envs, seeds, record)

    monkeypatch.setattr(maxher, "evaluate", counting)
    hist = train(Config(strategy="future", hidden=8, episodes=8, batch_size=8, n_eval=2, eval_every=3),
                 env_factory=GymLikeMaze)
    assert len(calls) == 4  # episodes 1, 4, 7 and 8
    ev = hist["eval_success"]
    assert ev[1] == ev[2] == ev[0] and ev[4] == ev[5] == ev[3] and not np.isnan(ev).any()


def test_max_her_in_batches_equals_one_batch_and_leaves_t_100_whole():
    """Catches the chunked T x T scoring skipping, repeating or misaligning candidates, and a batch size
    that would split the paper's T = 100 (changing every published number in the last bits)."""
    rng = np.random.default_rng(0)
    T = 300
    ep = Episode(rng.normal(size=(T + 1, 4)), rng.normal(size=(T + 1, 2)), rng.uniform(-1, 1, (T, 2)), rng.normal(size=2))
    agent = Agent(4, 2, 2, Config(env="PointMaze_UMaze-v3").resolved(), rng)
    env = adapted_stand_in()
    whole = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=T * T)
    for rows in (1, 1000, maxher.MAX_HER_ROWS):
        parts = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=rows)
        np.testing.assert_allclose(parts[1], whole[1], rtol=1e-12)
        assert np.array_equal(parts[0], whole[0])
    assert maxher.MAX_HER_ROWS >= 100 * 100


def test_maze_defaults_are_documented_and_used():
    """Catches the maze defaults drifting from the README's table, or leaking into the paper's tasks."""
    maze = Config(env="PointMaze_UMaze-v3").resolved()
    readme = (HERE / "README.md").read_text()
    for name, value in maxher.TASK_DEFAULTS["gym"].items():
        assert getattr(maze, name) == value
        if value is not None:
            assert f"| `--{name.replace('_', '-')}` | {value:g} |" in readme, name
    assert Config(dim=2).resolved().hidden == 20 and Config(dim=2).resolved().depth == 1
    assert Agent(4, 2, 2, maze, np.random.default_rng(0)).actor.sizes == [6, 64, 64, 2]


def test_maze_goal_recorder_only_reads_and_the_study_tables_recompute(tmp_path):
    """Catches the goal figure's recorder changing the run it records (it must be the study's own run of that
    seed, bit for bit), recording the wrong goal, or maze.py --from failing on its own saved numbers."""
    import maze

    make = adapted_stand_in
    cfg = Config(strategy="max", hidden=8, episodes=5, batch_size=8, n_eval=1, eval_every=2)
    records, recorded = maze.record_max_her_goals(cfg, env_factory=make)
    plain = train(cfg, env_factory=make)
    assert np.array_equal(recorded["critic_loss"], plain["critic_loss"], equal_nan=True)
    assert len(records) == 5 and all(np.any(np.all(r["ag"][1:] == r["chosen"], axis=1)) for r in records)
    assert all(np.array_equal(r["chosen"], r["ag"][1 + np.argmax(r["delta"])]) for r in records)
    records[1] = {k: (v[:-3] if k in ("ag", "delta") else v) for k, v in records[1].items()}  # a shorter episode
    maze.save_goals(records, tmp_path / "goals.npz")
    back = maze.load_goals(tmp_path / "goals.npz")
    assert all(np.array_equal(a[k], b[k]) for a, b in zip(records, back) for k in ("ag", "delta", "goal", "chosen"))
    runs = [dict(maze.numbers(train(dataclasses.replace(cfg, strategy=s, seed=k), env_factory=make)))
            for s in ("future", "max") for k in range(2)]
    saved = tmp_path / "m.json"
    saved.write_text(json.dumps({"env": "stand-in", "seeds": 2, "runs": runs, "table": {}}))
    maze.main(["--from", str(saved), "--figures", str(tmp_path / "fig")])
    text = (tmp_path / "m.md").read_text()
    assert "| max |" in text and "wall time per run" in text and (tmp_path / "fig_curves.png").exists()



def test_maze_add_trains_only_the_missing_strategy_on_the_saved_seeds_and_merges_it(tmp_path, monkeypatch):
    """Catches --add retraining what is saved, using other seeds or episodes, or leaving max-soft's control
    comparison out of the merged table."""
    import maze

    def fake_run(strategy, seed, auc):
        curve = [auc] * 5
        return {"strategy": strategy, "seed": seed, "episodes": 5, "episodes_to_90": 6, "reached_90": False,
                "final_success": auc, "auc": auc, "diverged": None, "wall_time": 1.0, "eval_success": curve}

    asked = []

    def fake_train_groups(groups, jobs, numbers):
        (configs,) = groups.values()
        asked.extend(configs)
        return {k: [fake_run(c.strategy, c.seed, 0.5) for c in configs] for k in groups}

    monkeypatch.setattr(maze, "train_groups", fake_train_groups)
    monkeypatch.setattr(maze.maxher, "make_env", lambda cfg: None)
    runs = [fake_run(s, maze.FIRST_SEED + k, 0.2 + 0.1 * k) for s in ("future", "max-soft") for k in range(2)]
    saved = tmp_path / "m.json"
    saved.write_text(json.dumps({"env": "stand-in", "seeds": 2, "runs": runs, "table": {}}))
    maze.main(["--from", str(saved), "--add", "episode", "max-soft", "--figures", str(tmp_path / "fig")])
    assert [(c.strategy, c.seed, c.episodes) for c in asked] == [("episode", 3000, 5), ("episode", 3001, 5)]
    merged = json.loads(saved.read_text())["runs"]
    assert [r["strategy"] for r in merged] == ["future"] * 2 + ["episode"] * 2 + ["max-soft"] * 2
    assert "max-soft against `episode`" in (tmp_path / "m.md").read_text()


def robotics_or_skip():
    pytest.importorskip("mujoco", reason="the optional extras are not installed: pip install -r requirements-extra.txt")
    pytest.importorskip("gymnasium_robotics", reason="the optional extras are not installed: "
                        "pip install -r requirements-extra.txt")


def test_smoke_real_point_maze_trains_from_the_command_line(tmp_path):
    """Runs a few episodes of `python maxher.py --env PointMaze_UMaze-v3` on the real MuJoCo maze
    (skipped, with its reason, without the extras): catches the adapter missing what the real env does."""
    robotics_or_skip()
    proc = run_cli("--env", "PointMaze_UMaze-v3", "--strategy", "max", "--episodes", "2", "--n-eval", "1",
                   "--out", tmp_path, "--quiet", timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run,) = tmp_path.iterdir()
    hist = maxher.load_history(run / "max" / "seed0")
    assert hist["train_length"].tolist() == [300, 300] and hist["config"]["depth"] == 2
    assert hist["config"]["env"] == "PointMaze_UMaze-v3" and (run / "curves.png").exists()
    assert_one_line_error(run_cli("--env", "PointMaze_Nope-v3", "--out", tmp_path), "PointMaze_Nope")


# ----------------------------------------------------------------------------
def run_cli(*args, timeout=120, **kwargs):
    return subprocess.run([sys.executable, str(HERE / "maxher.py"), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, **kwargs)


def assert_one_line_error(proc, fragment):
    """Exit status 2, no traceback, and one line that says what is wrong."""
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("maxher.py: error: "), proc.stderr
    assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A run folder of one tiny 1D run, made once for the tests that read one."""
    out = tmp_path_factory.mktemp("trained")
    assert maxher.main(["--episodes", "2", "--out", str(out), "--quiet", "--no-plot"]) == 0
    (run,) = out.iterdir()
    return run / "max" / "seed0"


BAD_FLAGS = [  # (flags, what the one line must say)
    (["--strategy", "maxx"], "invalid choice: 'maxx'"), (["--dim", "3"], "invalid choice: 3"),
    (["--episodes", "0"], "expected a positive integer"), (["--seeds", "0"], "expected a positive integer"),
    (["--episodes", "ten"], "expected a positive integer, got 'ten'"), (["--gamma", "1.5"], "gamma must lie in (0, 1)"),
    (["--bogus"], "unrecognized arguments: --bogus"), (["--seed", "-1"], "seed must be non-negative"),
    (["--seed", "1.5"], "invalid int value: '1.5'"), (["--gamma", "nan"], "gamma must be a finite number"),
    (["--dt", "inf"], "dt must be a finite number"), (["--dt", "50"], "dt must be a finite number in (0, 10]"),
    (["--tolerance", "inf"], "tolerance must be a finite number"),
    (["--tolerance", "5"], "most episodes would start solved"),
    (["--dim", "2", "--tolerance", "3"], "tolerance must lie in [1e-06, 1.5)"),
    (["--tolerance", "1e-9"], "tolerance must lie in [1e-06, 5)"),
    (["--lr-critic", "-1"], "learning rates must be positive"),
    (["--eval-episodes", "3"], "--eval-episodes does nothing without --eval"),
    (["--strategy", "max", "--k", "3"], "--k does nothing with --strategy max"),
    (["--strategy", "future", "--alpha", "2"], "--alpha does nothing with --strategy future"),
    (["--buffer-size", str(10 ** 12)], "needs about"), (["--hidden", str(10 ** 9)], "needs about"),
    (["--n-eval", str(10 ** 9)], "needs about"), (["--seeds", str(10 ** 9)], "needs about"),
    (["--strategy", "future", "--k", str(10 ** 6)], "needs about"),
    (["--max-steps", str(10 ** 9)], "needs about"),
    (["--env", "PointMaze_UMaze-v3", "--dim", "2"], "--dim does nothing with --env PointMaze_UMaze-v3"),
    (["--env", "PointMaze_UMaze-v3", "--tolerance", "0.1"], "--tolerance does nothing with --env"),
    (["--continuing"], "--continuing does nothing with the paper's tasks"),
    (["--env", ""], "env must be 'point' or a Gymnasium env id"),
    (["--depth", "0"], "expected a positive integer"), (["--eval-every", "0"], "expected a positive integer"),
    (["--eval", "/nonexistent/run"], "holds no trained run"), (["--resume", "/nonexistent/run"], "no plan.json"),
    (["--eval", "RUN", "--strategy", "max"], "--strategy does nothing with --eval"),
    (["--eval", "RUN", "--resume", "RUN"], "two different modes"),
    (["--resume", "RUN", "--episodes", "5"], "--episodes does nothing with --resume"),
]


@pytest.mark.parametrize("flags, fragment", BAD_FLAGS, ids=[" ".join(f)[:40] for f, _ in BAD_FLAGS])
def test_cli_bad_input_exits_2_with_one_line_and_no_traceback(flags, fragment, tmp_path, trained_run):
    """Catches a CLI mistake that prints a traceback, exits with another status, hangs, or starts a run folder."""
    flags = [str(trained_run) if f == "RUN" else f for f in flags]
    out = [] if "--eval" in flags or "--resume" in flags else ["--out", tmp_path]
    start = time.perf_counter()
    assert_one_line_error(run_cli(*flags, *out, timeout=60), fragment)
    assert time.perf_counter() - start < 30  # refused up front, not after allocating or training
    assert not any(tmp_path.iterdir())  # nothing was started


@pytest.mark.parametrize("where, fragment", [("file", "cannot make a run folder there (File exists)"),
                                              ("/dev/null", "cannot make a run folder there"),
                                              ("/dev/null/sub", "Not a directory"),
                                              ("/proc/maxher-runs", "cannot make a run folder there")])
def test_cli_unusable_out_folder_is_one_line(where, fragment, tmp_path):
    """Catches a traceback when --out names a file, /dev/null or a place nobody can write."""
    if where == "file":
        where = tmp_path / "a-file"
        where.write_text("not a folder")
    assert_one_line_error(run_cli("--episodes", "1", "--out", where), fragment)


def test_cli_corrupt_or_mismatched_parameter_file_is_one_line(trained_run, tmp_path):
    """Catches BadZipFile/EOFError tracebacks from a truncated actor.npz, and a mismatched one accepted."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    whole = (run / "actor.npz").read_bytes()
    (run / "actor.npz").write_bytes(whole[:len(whole) // 2])
    assert_one_line_error(run_cli("--eval", run), "actor.npz is not a readable .npz parameter file")
    MLP([3, 7, 1]).save(run / "actor.npz")
    assert_one_line_error(run_cli("--eval", run), "needs {'W1': (2, 4)")


def test_cli_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    """Catches a full disk turning into chained tracebacks instead of one line naming the file."""
    import errno
    import tooling

    def full(path, write):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(tooling, "atomic_write", full)
    monkeypatch.setattr(maxher, "atomic_write", full)
    monkeypatch.setattr(maxher, "atomic_write_text", lambda path, text: full(path, None))
    monkeypatch.setattr(nets, "atomic_write", full)
    with pytest.raises(SystemExit, match="^2$"):
        maxher.main(["--episodes", "1", "--out", str(tmp_path), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("maxher.py: error: cannot write ")
    assert err[0].endswith("plan.json: No space left on device (see --help)")


def test_cli_help_lists_the_registry():
    """Catches --strategy choices that are not exactly the registry's (plus 'all')."""
    proc = subprocess.run([sys.executable, str(HERE / "maxher.py"), "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    assert "--strategy {" + ",".join([*STRATEGIES, "all"]) + "}" in proc.stdout.replace("\n", "")
    assert "--eval RUN_DIR" in proc.stdout


def test_cli_run_folder_and_eval(tmp_path, capsys):
    """Catches a run folder missing a file, half-written files, and --eval failing on a real run."""
    assert maxher.main(["--dim", "2", "--strategy", "future", "--episodes", "3", "--out", str(tmp_path),
                        "--quiet"]) == 0
    (run,) = tmp_path.iterdir()
    leaf = run / "future" / "seed0"
    for name in ("config.json", "metrics.csv", "history.npz", "actor.npz", "critic.npz", "summary.json"):
        assert (leaf / name).is_file(), name
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"
    lines = (leaf / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("episode,train_return") and len(lines) == 4
    assert json.loads((leaf / "config.json").read_text())["hidden"] == 20
    hist = maxher.load_history(leaf)
    assert hist["eval_success"].shape == (3,) and hist["q_snapshots"]["q"].shape == (2, 41, 41)
    assert not [p for p in tmp_path.rglob(".tmp-*")]  # no half-written files
    capsys.readouterr()
    assert maxher.main(["--eval", str(run), "--eval-episodes", "4"]) == 0
    assert "success rate" in capsys.readouterr().out
    assert (leaf / "eval_trajectories.png").is_file()
    # a critic of the wrong shape is a clear error, exit status 2
    MLP([3, 7, 1]).save(leaf / "critic.npz")
    with pytest.raises(SystemExit, match="^2$"):
        maxher.main(["--eval", str(leaf)])
    assert "needs" in capsys.readouterr().err


def test_cli_several_strategies_and_seeds(tmp_path, capsys):
    """Catches --strategy all / --seeds losing runs or writing them to the wrong folders."""
    assert maxher.main(["--strategy", "all", "--seeds", "2", "--episodes", "2", "--jobs", "2",
                        "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    assert sorted(p.name for p in run.iterdir() if p.is_dir()) == sorted(STRATEGIES)
    assert (run / "max" / "seed1" / "actor.npz").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary) == 2 * len(STRATEGIES)
    out = capsys.readouterr().out
    assert all(s in out for s in STRATEGIES)


def test_cli_divergence_writes_results_and_says_where(tmp_path, capsys):
    """Catches a diverged run that exits 0, hides where it diverged, or writes nothing."""
    code = maxher.main(["--episodes", "3", "--lr-critic", "1e200", "--no-clip-target",
                        "--out", str(tmp_path), "--quiet"])
    assert code == 1
    err = capsys.readouterr().err
    assert "max seed 0 stopped: non-finite loss at episode 1, step" in err  # diverges in its first episode
    (run,) = tmp_path.iterdir()
    assert json.loads((run / "max" / "seed0" / "summary.json").read_text())["diverged"]
    assert "1 (1 diverged)" in (run / "summary.txt").read_text()
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"  # a run with no finished episode still plots


# -- Ctrl-C, SIGTERM and --resume ---------------------------------------------------
def session_processes(sid):
    """Pids of the live processes in session ``sid`` (a CLI started with start_new_session=True and its workers)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":  # field 6 of stat: the session id
                pids.append(int(entry))
    return pids


def interrupted_cli(tmp_path, flags, sig, to_group, after_saved):
    """Start the CLI in its own session, wait until ``after_saved`` runs are saved, send ``sig`` (to the
    whole process group, as a terminal's Ctrl-C does, or to the main process only); return what it did."""
    proc = subprocess.Popen([sys.executable, str(HERE / "maxher.py"), *flags, "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while len(list(tmp_path.glob("*/*/seed*/summary.json"))) < after_saved or not list(tmp_path.glob("*/plan.json")):
        assert proc.poll() is None and time.time() < deadline, "the run ended before it could be interrupted"
        time.sleep(0.05)
    time.sleep(1.0)  # well inside a run
    sent = time.time()
    (os.killpg if to_group else os.kill)(proc.pid, sig)
    out, err = proc.communicate(timeout=60)
    took = time.time() - sent
    time.sleep(0.2)
    return proc.returncode, out, err, took, session_processes(proc.pid)


def metrics(run_dir):
    """{run: its saved arrays, wall time aside} for every run of a run folder."""
    out = {}
    for npz in sorted(run_dir.glob("*/seed*/history.npz")):
        with np.load(npz) as data:
            out[str(npz.parent.relative_to(run_dir))] = {k: data[k] for k in data.files if k != "wall_time"}
    return out


def test_ctrl_c_on_a_single_run_keeps_every_finished_episode(tmp_path):
    """Catches Ctrl-C losing every finished episode, leaving an empty folder, a traceback or a half-written file."""
    code, out, err, took, left = interrupted_cli(tmp_path, ["--dim", "2", "--episodes", "300", "--quiet"],
                                                 signal.SIGINT, to_group=True, after_saved=0)
    assert code == 130 and took < 5 and not left
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("maxher.py: stopped by SIGINT: 0 of 1 runs finished and 1 saved up to the last "
                           "finished episode")
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "max" / "seed0" / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["episodes"] < 300
    assert len((run / "max" / "seed0" / "metrics.csv").read_text().splitlines()) == summary["episodes"] + 1
    assert not list(tmp_path.rglob(".tmp-*"))


@pytest.mark.parametrize("sig, to_group", [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_interrupted_sweep_saves_what_ran_leaves_no_worker_and_resumes_bit_for_bit(tmp_path, sig, to_group):
    """Catches a sweep that runs its queue after Ctrl-C, discards finished runs, leaves orphan workers on
    SIGTERM, or resumes into numbers that differ from an uninterrupted sweep."""
    flags = ["--dim", "2", "--strategy", "future", "--seeds", "4", "--episodes", "100", "--jobs", "2", "--quiet"]
    code, out, err, took, left = interrupted_cli(tmp_path / "cut", flags, sig, to_group, after_saved=1)
    assert code == 128 + sig and took < 5 and not left, (code, took, left)
    (run,) = (tmp_path / "cut").iterdir()
    assert f"maxher.py: stopped by {signal.Signals(sig).name}: " in err and f"--resume {run}" in err
    saved = [json.loads(p.read_text()) for p in run.glob("future/seed*/summary.json")]
    assert 1 <= sum(not s["interrupted"] for s in saved) < 4  # the finished runs, not the queue
    assert all(0 <= s["episodes"] < 100 for s in saved if s["interrupted"])  # 0: stopped in its first episode
    assert "interrupted" in (run / "summary.txt").read_text()
    resumed = run_cli("--resume", run, "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    whole = run_cli(*flags, "--out", tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    (reference,) = (tmp_path / "whole").iterdir()
    a, b = metrics(run), metrics(reference)
    assert sorted(a) == [f"future/seed{s}" for s in range(4)] and sorted(a) == sorted(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name])
        for key in a[name]:
            assert np.array_equal(a[name][key], b[name][key], equal_nan=True), (name, key)
    assert (run / "summary.txt").read_text() == (reference / "summary.txt").read_text()
    assert (run / "curves.png").is_file()


def test_resume_of_a_finished_sweep_trains_nothing(tmp_path, capsys):
    """Catches --resume retraining runs that were already complete."""
    assert maxher.main(["--seeds", "2", "--episodes", "2", "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    before = {p: p.stat().st_mtime_ns for p in run.glob("*/seed*/history.npz")}
    assert maxher.main(["--resume", str(run), "--quiet", "--no-plot"]) == 0
    assert {p: p.stat().st_mtime_ns for p in run.glob("*/seed*/history.npz")} == before


def test_collapse_report_reads_a_run_folder(trained_run):
    """Catches the 1D collapse analysis breaking on a real run folder, or a remedy that is not a valid Config."""
    import groundtruth

    text = groundtruth.collapse_report(str(trained_run.parent.parent))
    lines = text.splitlines()
    assert lines[0].startswith("strategy") and lines[1].split()[:2] == ["max", "0"]
    for change in groundtruth.REMEDIES.values():
        Config(dim=1, **change)


# ----------------------------------------------------------------------------
# sweep.py: the statistics, against values worked out by hand
# ----------------------------------------------------------------------------
def test_mann_whitney_without_ties_by_hand():
    """Catches a Mann-Whitney U or p-value that differs from the hand computation."""
    # x all below y: U_x = 0, mean n1 n2 / 2 = 4.5, variance n1 n2 (n + 1) / 12 = 5.25,
    # z = (4.5 - 0.5) / sqrt(5.25), two-sided p = erfc(z / sqrt 2) = 0.0808556
    u, p = sweep.mann_whitney_u([1, 2, 3], [4, 5, 6])
    assert u == 0.0
    assert p == pytest.approx(math.erfc(4 / math.sqrt(5.25) / math.sqrt(2)), rel=1e-12)
    assert p == pytest.approx(0.0808556, abs=1e-7)
    assert sweep.mann_whitney_u([4, 5, 6], [1, 2, 3])[0] == 9.0


def test_mann_whitney_with_ties_by_hand():
    """Catches a tie correction that is missing or wrong."""
    # pooled 1,1,1 -> rank 2; 2,2,2 -> 5; 3,3 -> 7.5; 5 -> 9.  R_x = 2+2+5+9 = 18, U_x = 18 - 10 = 8.
    # tie term sum(t^3 - t) = 24 + 24 + 6 = 54; var = 20/12 * (10 - 54/72) = 15.41667
    u, p = sweep.mann_whitney_u([1, 1, 2, 5], [1, 2, 2, 3, 3])
    assert u == 8.0
    assert p == pytest.approx(math.erfc((2 - 0.5) / math.sqrt(20 / 12 * 9.25) / math.sqrt(2)), rel=1e-12)
    assert sweep.mann_whitney_u([3, 3], [3, 3, 3]) == (3.0, 1.0)  # all tied: no evidence
    assert sweep.average_ranks([3, 1, 3, 2]).tolist() == [3.5, 1.0, 3.5, 2.0]


def test_bootstrap_intervals():
    """Catches bootstrap intervals that do not approach the normal-theory interval."""
    rng = np.random.default_rng(0)
    assert sweep.bootstrap_ci([4.0] * 7, np.median, rng) == (4.0, 4.0)
    x = np.random.default_rng(1).normal(10.0, 2.0, size=400)
    lo, hi = sweep.bootstrap_ci(x, np.mean, rng)
    half = 1.96 * x.std() / math.sqrt(len(x))  # the normal-theory interval it should approach
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    lo, hi = sweep.bootstrap_diff_ci(x + 5.0, x, np.mean, rng)
    assert lo < 5.0 < hi and hi - lo == pytest.approx(math.sqrt(2) * 2 * half, rel=0.15)


def test_sweep_command_writes_tables_and_recomputes_them(tmp_path, capsys):
    """Catches a sweep whose tables cannot be regenerated from the saved numbers."""
    out = tmp_path / "s"
    sweep.main(["--seeds", "2", "--tasks", "1D", "--strategies", "future", "max", "--episodes", "3",
                "--jobs", "1", "--out", str(out)])
    saved = json.loads((tmp_path / "s.json").read_text())
    assert [r["strategy"] for r in saved["runs"]["1D"]] == ["future", "future", "max", "max"]
    assert set(saved["table"]["1D"]) == {"future", "max"} and "p_vs_future" in saved["table"]["1D"]["max"]
    text = (tmp_path / "s.md").read_text()
    assert "| max |" in text and "Mann-Whitney" in text
    sweep.main(["--from", str(tmp_path / "s.json")])
    assert (tmp_path / "s.md").read_text() == text  # the same tables from the saved numbers


def test_spearman_by_hand():
    """Catches a rank correlation that differs from the hand computation."""
    assert sweep.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert sweep.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (1, 2, 3) against (1, 3, 2): 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 2 / 24 = 0.5
    assert sweep.spearman([1, 2, 3], [5, 9, 7]) == pytest.approx(0.5)
    assert np.isnan(sweep.spearman([1, 1, 1], [1, 2, 3]))


# ----------------------------------------------------------------------------
# experiments.ipynb, the README and CI
# ----------------------------------------------------------------------------
def printed(cell):
    """The text a code cell printed (its stdout streams)."""
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream"
                   and o.get("name") == "stdout")


def test_notebook_executes_cleanly_and_its_saved_outputs_are_current():
    """Catches a notebook cell that fails on the current code, and saved outputs that the code no longer prints."""
    import nbclient
    import nbformat

    saved = nbformat.read(HERE / "experiments.ipynb", as_version=4)
    nb = nbformat.read(HERE / "experiments.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(HERE)}})
    client.execute()  # raises CellExecutionError on the first failing cell (the notebook's own asserts)
    for i, (old, new) in enumerate(zip(saved.cells, nb.cells)):
        if new.cell_type == "code":
            assert printed(new) == printed(old), f"cell {i} prints something else now: re-run the notebook"


def test_committed_notebook_carries_its_outputs_and_is_small():
    """Catches a notebook committed without its outputs, or one too large to review."""
    import nbformat

    path = HERE / "experiments.ipynb"
    nb = nbformat.read(path, as_version=4)
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code_cells), "run the notebook before committing it"
    pngs = sum("image/png" in o.get("data", {}) for c in code_cells for o in c.get("outputs", []))
    assert pngs >= 6  # delta landscape, Fig. 1-4 for 1D and 2D, Fig. 5, Fig. 6, goal statistics
    assert path.stat().st_size < 5 * 2 ** 20


def test_single_run_ordering_probability_by_hand():
    """Catches a wrong count of the one-seed-per-method comparisons that show the paper's ordering."""
    import ablation

    # final < future < max holds for (1, 2, 3), (1, 2, 4), (1, 3, 4), (2, 3, 4) out of 2 * 2 * 2 = 8 combinations
    e90 = {"final": [1, 2], "future": [2, 3], "max": [3, 4]}
    assert ablation.single_run_ordering(e90) == pytest.approx(4 / 8)
    assert ablation.single_run_ordering({"final": [5], "future": [5], "max": [6]}) == 0.0  # a tie is no ordering
    assert set(ablation.SETTINGS["paper (all of them)"]) == set(maxher.PAPER)
    for change in ablation.SETTINGS.values():
        Config(dim=2, **change)


def test_paper_preset_runs_the_printed_algorithm(tmp_path):
    """Catches --preset paper that does not apply the printed choices, or overrides a flag given explicitly."""
    assert maxher.main(["--preset", "paper", "--eps-schedule", "step", "--episodes", "2", "--out", str(tmp_path),
                        "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    cfg = json.loads((run / "max" / "seed0" / "config.json").read_text())
    assert cfg["eps_schedule"] == "step"  # given explicitly: it wins
    assert all(cfg[k] == v for k, v in maxher.PAPER.items() if k != "eps_schedule")
    agent = Agent(1, 1, 1, Config(hidden=3).resolved(), np.random.default_rng(0))
    batch = Batch(np.zeros((4, 1)), np.zeros((4, 1)), np.full(4, 100.0), np.zeros((4, 1)), np.zeros((4, 1)), np.ones(4))
    with_done = bellman_target(agent, batch.r, batch.o2, batch.g, batch.done, 0.5, (-np.inf, np.inf))
    assert np.array_equal(with_done, batch.r)  # terminal: no bootstrap
    printed = dataclasses.replace(Config(hidden=3), terminal_in_target=False, printed_target_update=True).resolved()
    before = agent.critic.params.flat.copy()
    maxher.optimise(agent, batch, printed, (-np.inf, np.inf))
    assert np.array_equal(agent.critic_targ.params.flat, agent.critic.params.flat)  # erratum 1 as printed
    assert not np.array_equal(agent.critic.params.flat, before)


def test_ci_runs_the_readme_test_command():
    """Catches CI running a different test command from the README's."""
    readme = (HERE / "README.md").read_text()
    ci = (HERE / ".ci" / "run").read_text()
    command = "python -m pytest -q"
    assert f"pip install -r requirements.txt && {command}" in readme.split("## ")[0]  # the first screen
    assert ci.strip().splitlines()[-1] == command
    assert "pip install" in ci and "-r requirements.txt" in ci
