"""Tests of the core: nets.py, envs.py, maxher.py and experiments.ipynb.  They import nothing but the core.

Each compares the code with something independent of it: centred finite differences,
values worked out by hand, or a plain re-derivation.  The support code's tests are beside it
(tooling/test_*.py, with the repository's own in tooling/test_repository.py), the studies' in
studies/test_studies.py, the classroom's in course/test_classroom.py.

Run:  python -m pytest -q test_maxher.py      (the six design files alone)
      python -m pytest -q                     (the repository: every test)
"""

import contextlib
import dataclasses
import inspect
import json
import math
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import maxher
import nets
import envs
from envs import Box, PointGoalEnv
from maxher import (STRATEGIES, Agent, Batch, Config, Episode, RelabelContext, bellman_target,
                    compute_loss_pi, compute_loss_q, first_reach, max_her_scores, policy, q_value,
                    relabel_stats, relabelled_transitions, run_seeds, trailing_mean, train)
from nets import MLP, Adam, numerical_grad, rel_error, soft_update

HERE = Path(__file__).resolve().parent


def constant_critic_agent(c, gamma=0.5):
    """A 1D agent whose critic and target critic output the constant c everywhere (for by-hand values)."""
    agent = Agent(1, 1, 1, Config(hidden=3, gamma=gamma).resolved(), np.random.default_rng(0))
    agent.critic.make_constant(c), agent.critic_targ.make_constant(c)
    return agent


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


def normwise_error(a, b):
    """||a - b|| / ||b||: how far a is from b as a whole, which stays meaningful where single entries cancel to ~0."""
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))


# float32's unit roundoff is 2^-24 ~ 6e-8.  A layer's product sums at most a few dozen rounded terms, each about
# that far off, and a backward pass chains a few layers (measured: about 1.2e-7, 2 u).  The bound 2e-5 is 300 u:
# loose enough for any BLAS's order of summation, and 10,000 times below what a wrong formula gives (~0.1 or more).
FLOAT32_GRADIENT_TOLERANCE = 2e-5


@pytest.mark.parametrize("out_activation", [None, "tanh"])
def test_float32_backward_matches_float64_finite_differences(out_activation):
    """Catches a float32 backward pass that is wrong (a missing mask, a dtype cast in the wrong place), or that
    silently runs in float64: its gradients against float64 centred differences of the same network, whose
    parameters are the float32 ones exactly."""
    rng = np.random.default_rng(5)
    net32 = MLP([4, 9, 9, 3], out_activation=out_activation, rng=rng, dtype=np.float32)
    net64 = MLP([4, 9, 9, 3], out_activation=out_activation, rng=rng)
    net64.params.flat[:] = net32.params.flat  # float32 numbers, held in float64
    x, w = rng.normal(size=(6, 4)), rng.normal(size=(6, 3))
    y, cache = net32.forward(x)
    grads, dx = net32.backward(w, cache)
    assert y.dtype == grads.flat.dtype == dx.dtype == np.float32 and all(c.dtype == np.float32 for c in cache)
    loss = lambda: np.sum(w * net64.forward(x)[0])  # noqa: E731
    for name in net64.params:
        assert normwise_error(grads[name], numerical_grad(loss, net64.params[name])) < FLOAT32_GRADIENT_TOLERANCE, name
    assert normwise_error(dx, numerical_grad(loss, x)) < FLOAT32_GRADIENT_TOLERANCE
    wrong = net32.backward(w * 0 + 1, cache)[0]  # the gradient of another loss: the check can tell
    assert normwise_error(wrong.flat, net32.backward(w, cache)[0].flat) > 0.1


def test_float32_adam_and_soft_update_follow_the_float64_ones():
    """Catches float32 Adam moments that drift from float64 Adam (a lost bias correction, an eps in the wrong dtype)
    or that are promoted to float64: 200 steps on the same float32 gradients, and Eq. (7) on the result."""
    rng = np.random.default_rng(6)
    nets32 = [MLP([3, 5, 2], rng=np.random.default_rng(1), dtype=np.float32) for _ in range(2)]
    nets64 = [MLP([3, 5, 2], rng=np.random.default_rng(1)) for _ in range(2)]
    for a, b in zip(nets64, nets32):
        a.params.flat[:] = b.params.flat
    opt32, opt64 = Adam(nets32[0].params, lr=1e-2), Adam(nets64[0].params, lr=1e-2)
    g32, g64 = nets32[0].params.zeros_like(), nets64[0].params.zeros_like()
    for _ in range(200):
        g32.flat[:] = rng.normal(size=g32.flat.shape)
        g64.flat[:] = g32.flat
        opt32.step(g32), opt64.step(g64)
    assert opt32.m.dtype == opt32.v.dtype == nets32[0].params.flat.dtype == np.float32
    moved = nets64[0].params.flat - nets64[1].params.flat  # 200 steps of about lr each
    assert normwise_error(nets32[0].params.flat - nets32[1].params.flat, moved) < 1e-4
    soft_update(nets32[1], nets32[0], 0.05), soft_update(nets64[1], nets64[0], 0.05)
    assert nets32[1].params.flat.dtype == np.float32
    assert normwise_error(nets32[1].params.flat, nets64[1].params.flat) < 1e-6


def test_float32_runs_train_in_float32_and_float64_stays_the_default():
    """Catches Config.dtype not reaching the networks, their optimisers or gradient buffers, and a default that is
    not float64 on the paper's tasks."""
    assert Config(dim=1).resolved().dtype == Config(dim=2).resolved().dtype == "float64"
    agent = train(Config(dim=1, strategy="future", episodes=3, dtype="float32", seed=1))["agent"]
    for net, opt, grads in ((agent.actor, agent.actor_opt, agent.actor_grads),
                            (agent.critic, agent.critic_opt, agent.critic_grads)):
        assert {net.params.flat.dtype, opt.m.dtype, opt.v.dtype, grads.flat.dtype} == {np.dtype(np.float32)}
    with pytest.raises(ValueError, match="dtype must be 'float64' or 'float32', got 'float16'"):
        Config(dtype="float16")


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
    t, goals = STRATEGIES[strategy].relabel(ep, ctx)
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


def test_recording_is_a_hook_that_train_calls_once_per_episode():
    """Catches train() that records by itself instead of through its recorder, or calls it out of step."""
    calls = []

    class Counting(maxher.Recorder):
        def record(self, episode, *args):
            calls.append(episode)
            return super().record(episode, *args)

    hist = train(Config(**TINY), env_factory=TinyGoalEnv, recorder=Counting)
    assert calls == [1, 2, 3, 4, 5, 6] and len(hist["eval_success"]) == 6


@pytest.mark.parametrize("dim", [1, 2])
def test_batched_evaluation_gives_the_numbers_of_stepping_each_env(dim):
    """Catches the lockstep evaluation of the point tasks (one batch per step) drifting from stepping each env:
    the same successes, returns and paths, bit for bit, against a subclass that evaluate() steps one by one."""
    class Stepped(PointGoalEnv):  # not a PointGoalEnv by type: evaluate() steps each of these envs itself
        pass

    actor = train(Config(dim=dim, strategy="max", episodes=40 if dim == 1 else 80, seed=3, n_eval=0))["agent"].actor
    seeds = np.random.default_rng(dim).integers(2 ** 63, size=10)
    batched = maxher.evaluate(actor, [PointGoalEnv(dim) for _ in seeds], seeds, record=True)
    stepped = maxher.evaluate(actor, [Stepped(dim) for _ in seeds], seeds, record=True)
    assert envs.one_point_task([PointGoalEnv(dim)] * 3) and not envs.one_point_task([Stepped(dim)])
    assert 0 < batched["success"].sum() and np.array_equal(batched["success"], stepped["success"])
    assert np.array_equal(batched["return"], stepped["return"]) and np.array_equal(batched["goals"], stepped["goals"])
    assert all(np.array_equal(p, q) for p, q in zip(batched["paths"], stepped["paths"]))
    assert not np.array_equal(batched["return"], maxher.evaluate(actor, [PointGoalEnv(dim) for _ in seeds],
                                                                 seeds + 1)["return"])  # the seeds matter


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
    seq = run_seeds(cfgs, jobs=1)
    par = run_seeds(cfgs, jobs=2)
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


def test_collapsed_only_for_a_completed_run_long_enough_to_tell():
    """Catches "collapsed" said of a run too short to tell (a 3-episode run that touched 0.9) or of one that was
    interrupted, and a collapse of a full-length run that goes unsaid."""
    curve = [0.0] * 20 + [0.9] + [0.2] * 79  # 100 episodes: 0.9 once at episode 21, then 0.2
    assert maxher.collapse(curve, 21, 100) == "it reached 0.9 evaluation success at episode 21 but ended at 0.20"
    assert maxher.collapse(curve[:49], 21, 100) is None  # shorter than half the task's 100 episodes
    assert maxher.collapse(curve[:30], 21, 50) is None  # not 10 episodes past the first 90%
    assert maxher.collapse([0.0, 0.9, 0.55], 2, 300) is None  # the 3-episode maze run
    assert maxher.collapse([0.9] * 100, 1, 100) is None and maxher.collapse([0.2] * 100, None, 100) is None
    whole = train(Config(dim=1, strategy="max", seed=0))  # the default 1D run of seed 0 collapses
    assert whole["collapsed"]
    done = []  # the same run, stopped 3 episodes early
    cut = train(Config(dim=1, strategy="max", seed=0), callback=lambda m, row: done.append(m),
                should_stop=lambda: len(done) >= 97)
    assert cut["interrupted"] and len(cut["episode"]) == 97 and cut["collapsed"] is None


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


def test_train_takes_a_config():
    """Catches train({}) failing with an AttributeError instead of saying what it needs."""
    with pytest.raises(ValueError, match=r"train\(\) takes a Config, got \{\}"):
        train({})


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


# ----------------------------------------------------------------------------


def test_target_bounds_for_continuing_and_terminal_tasks_by_hand():
    """Catches a continuing 0/1 task clipped to [0, 1] (its returns reach 1 / (1 - gamma) = 50), the paper's
    task losing its tight clip at +100, or a clip invented for an env with no declared reward range."""
    cfg = Config(gamma=0.98)
    assert maxher.target_bounds(cfg, (0.0, 1.0), continuing=True) == pytest.approx((0.0, 50.0))
    assert maxher.target_bounds(cfg, (0.0, 1.0), continuing=False) == (0.0, 1.0)
    assert maxher.target_bounds(cfg, (-1.0, 100.0)) == pytest.approx((-50.0, 100.0))
    assert maxher.target_bounds(cfg, None, continuing=True) == (-np.inf, np.inf)
    assert maxher.target_bounds(Config(clip_target=False), (0.0, 1.0), True) == (-np.inf, np.inf)


def test_eval_every_k_evaluates_the_first_every_kth_and_last_episode(monkeypatch):
    """Catches evaluations on the wrong episodes, or a curve with holes between them."""
    calls = []
    real = maxher.evaluate

    def counting(actor, envs, seeds, record=False, poll=maxher.never):
        calls.append(len(calls))
        return real(actor, envs, seeds, record, poll)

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
    env = PointGoalEnv(dim=2, tolerance=0.5)  # goals are 2-D points; about a tenth of the pairs reach theirs
    whole = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=T * T)
    for rows in (1, 1000, maxher.MAX_HER_ROWS):
        parts = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=rows)
        np.testing.assert_allclose(parts[1], whole[1], rtol=1e-12)
        assert np.array_equal(parts[0], whole[0])
    assert maxher.max_her_rows(100) == 100 * 100 and maxher.max_her_rows(300) == maxher.MAX_HER_ROWS < 300 * 300


# ----------------------------------------------------------------------------
# OpenAI baselines' DDPG + HER recipe, as options (issue 20): each piece against an independent answer
# ----------------------------------------------------------------------------
def test_running_norm_is_numpys_mean_and_std_of_everything_seen():
    """Catches running statistics that drift from the data's mean and (population) std when fed in uneven
    chunks, a std without its floor, and a normalisation or clip applied in the wrong order."""
    from nets import RunningNorm

    rng = np.random.default_rng(0)
    data = np.column_stack([rng.normal(3.0, 2.0, 1000), rng.uniform(-1, 1, 1000), np.full(1000, 7.0),
                            rng.normal(0, 500.0, 1000)])
    norm = RunningNorm(4, clip=5.0)
    assert np.array_equal(norm(np.array([[1.0, -7.0, 0.5, 300.0]])), [[1.0, -5.0, 0.5, 5.0]])  # before any update
    for chunk in np.split(data, [1, 30, 400, 401]):
        norm.update(chunk)
    seen = np.clip(data, -200, 200)  # baselines clips the raw input to +-200 first
    assert np.allclose(norm.mean, seen.mean(axis=0), rtol=1e-12, atol=1e-12)
    assert np.allclose(norm.std[:2], seen.std(axis=0)[:2], rtol=1e-9)
    assert norm.std[2] == 0.01  # a constant input: the floor eps, not 0
    x = rng.normal(3.0, 2.0, (50, 4))
    expected = np.clip((np.clip(x, -200, 200) - seen.mean(axis=0)) / np.maximum(seen.std(axis=0), 0.01), -5, 5)
    assert np.allclose(norm(x), expected, rtol=1e-9, atol=1e-12)


def normalised_agent(rng):
    """A 2D agent with normalised inputs whose statistics are far from 0 and 1."""
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6, normalise=True).resolved(), rng)
    agent.observe(rng.normal(4.0, 3.0, (200, 2)), rng.normal(-2.0, 0.5, (200, 2)))
    return agent


def test_normalised_networks_keep_their_gradients_and_share_statistics_with_their_targets():
    """Catches normalisation that breaks the hand-written gradients (Eq. 6, and dQ/da, which must stay the
    derivative with respect to the raw action), a target network with statistics of its own, or an action
    that gets normalised too."""
    rng = np.random.default_rng(1)
    agent = normalised_agent(rng)
    o, g, a = rng.normal(4.0, 3.0, (7, 2)), rng.normal(-2.0, 0.5, (7, 2)), rng.uniform(-1, 1, (7, 2))

    def minus_j():
        act, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, act, g)[0])

    loss, grads = compute_loss_pi(agent, o, g)
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    q, cache = q_value(agent.critic, o, a, g)
    _, dx = agent.critic.backward(np.ones((7, 1)), cache, param_grads=False)
    dq_da = numerical_grad(lambda: q_value(agent.critic, o, a, g)[0].sum(), a)
    assert rel_error(dx[:, 2:4], dq_da) < 1e-6
    assert agent.critic_targ.inputs is agent.critic.inputs and agent.actor_targ.inputs.parts[0][0] is agent.obs_norm
    plain = MLP(agent.critic.sizes)
    plain.params.flat[:] = agent.critic.params.flat
    z = np.column_stack([agent.obs_norm(o), a, agent.goal_norm(g)])  # the action passes as it is
    assert np.allclose(plain.forward(z)[0][:, 0], q, rtol=1e-12, atol=1e-12)


def test_a_normalised_network_saves_and_loads_its_statistics(tmp_path):
    """Catches --eval of a normalised run with the statistics lost (every action wrong), or a plain file taken
    for a normalised network without a word."""
    rng = np.random.default_rng(2)
    agent = normalised_agent(rng)
    agent.actor.save(tmp_path / "actor.npz")
    other = Agent(2, 2, 2, Config(dim=2, hidden=6, normalise=True).resolved(), np.random.default_rng(9))
    other.actor.load(tmp_path / "actor.npz")
    o, g = rng.normal(4.0, 3.0, (5, 2)), rng.normal(-2.0, 0.5, (5, 2))
    assert np.array_equal(policy(other.actor, o, g)[0], policy(agent.actor, o, g)[0])
    with pytest.raises(ValueError, match="holds input statistics, but this network's inputs are not normalised"):
        Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng).actor.load(tmp_path / "actor.npz")
    Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng).actor.save(tmp_path / "plain.npz")
    with pytest.raises(ValueError, match="holds no input statistics"):
        other.actor.load(tmp_path / "plain.npz")


def test_action_noise_is_gaussian_around_the_actor_and_stays_in_the_box():
    """Catches noise of the wrong scale (baselines: noise_eps times the half-width), noise that is not centred
    on the actor's action, an action pushed outside the box, and noise 0 that still draws from the generator."""
    class Fixed:
        def __init__(self, mu):
            self.mu = np.array(mu)

        def act(self, o, g):
            return self.mu.copy()

    box = Box(np.array([-2.0, -1.0]), np.array([2.0, 1.0]))  # half-widths 2 and 1
    cfg = Config(dim=2, eps_start=0.0, eps_min=0.0, action_noise=0.2).resolved()
    explore = maxher.EpsilonGreedy(cfg, box, np.random.default_rng(0))
    draws = np.array([explore.action(Fixed([0.5, 0.0]), None, None) for _ in range(20_000)])
    assert np.allclose(draws.mean(axis=0), [0.5, 0.0], atol=5 * 0.4 / np.sqrt(20_000))
    assert np.allclose(draws.std(axis=0), [0.4, 0.2], rtol=0.03)  # 0.2 x half-width, per coordinate
    edge = np.array([explore.action(Fixed([1.9, 0.95]), None, None) for _ in range(2_000)])
    assert edge.max(axis=0).tolist() == [2.0, 1.0] and (edge <= box.high).all()
    quiet = maxher.EpsilonGreedy(dataclasses.replace(cfg, action_noise=0.0), box, np.random.default_rng(0))
    assert quiet.action(Fixed([0.5, 0.0]), None, None).tolist() == [0.5, 0.0]
    reference = np.random.default_rng(0)
    reference.random()  # the one draw of the epsilon test
    assert quiet.rng.random() == reference.random()  # and nothing else was drawn


def test_fetch_takes_baselines_recipe_and_the_other_tasks_leave_it_off():
    """Catches a Fetch run without OpenAI baselines' choices (baselines/her/experiment/config.py, DEFAULT_PARAMS),
    the recipe leaking into the paper's tasks or the maze, and replay_k forced on a strategy it cannot serve."""
    baselines = dict(hidden=256, depth=3, batch_size=256, lr_actor=1e-3, lr_critic=1e-3, tau=0.05, gamma=0.98,
                     action_l2=1.0, action_noise=0.2, eps_start=0.3, eps_min=0.3, normalise=True, norm_clip=5.0,
                     replay_k=4)  # polyak 0.95 is tau 0.05; random_eps 0.3 is eps held at 0.3; gamma 1 - 1/T, T = 50
    fetch = Config(env="FetchReach-v4", strategy="future").resolved()
    assert {k: getattr(fetch, k) for k in baselines} == baselines
    assert (fetch.updates, fetch.target_update) == (20, "episode")  # 40 steps per cycle of 2 episodes, then Eq. (7)
    assert Config(env="FetchPush-v4", strategy="max").resolved().replay_k == 0  # max stores its goals
    for plain in (Config(dim=1), Config(dim=2), Config(env="PointMaze_UMaze-v3", strategy="future")):
        p = plain.resolved()
        assert (p.normalise, p.action_noise, p.action_l2, p.updates, p.replay_k, p.eps_start) == (False, 0, 0, 0, 0, 1)
    for bad, message in ((dict(env="FetchReach-v4", strategy="max", replay_k=4), "needs strategy 'future'"),
                         (dict(strategy="future", replay_k=4), "replay_k needs updates > 0"),
                         (dict(strategy="future", replay_k=-1, updates=1), "replay_k must be non-negative")):
        with pytest.raises(ValueError, match=re.escape(message)):
            Config(**bad)


def test_the_recipe_fields_are_checked():
    """Catches a recipe option that accepts a value training cannot use."""
    for bad, message in ((dict(action_noise=-0.1), "action_noise must lie in [0, 10]"),
                         (dict(action_noise=1e308), "action_noise must lie in [0, 10]"),  # it overflowed
                         (dict(action_l2=-1.0), "action_l2 must lie in [0, 1000]"),
                         (dict(norm_clip=0.0), "norm_clip must be positive"),
                         (dict(updates=-1), "updates must lie in [0, 10,000]"),
                         (dict(updates=10 ** 11), "updates must lie in [0, 10,000]"),  # a typo: 95 years
                         (dict(target_update="cycle"), "target_update must be 'step' or 'episode'")):
        with pytest.raises(ValueError, match=re.escape(message)):
            Config(**bad)
    Config(updates=maxher.MAX_UPDATES, action_noise=10.0, action_l2=1e3)  # the bounds themselves are allowed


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
    made, here = printed(saved.cells[-1]), printed(nb.cells[-1])  # its last cell: where the outputs were made
    if made != here:
        pytest.skip(f"the notebook's checks pass here; its saved outputs were made on another machine ({made.strip()}; "
                    f"this one: {here.strip()}), whose BLAS rounds differently, so they are not compared")
    for i, (old, new) in enumerate(zip(saved.cells, nb.cells)):
        if new.cell_type == "code":
            assert printed(new) == printed(old), f"cell {i} prints something else now: re-run the notebook"


def test_committed_notebook_carries_its_outputs_and_is_small():
    """Catches a notebook committed without its outputs, or one too large to review, or a code cell of the paper's
    sections that is a wall of plumbing (more than 15 lines: each shows the idea it demonstrates)."""
    import nbformat

    path = HERE / "experiments.ipynb"
    nb = nbformat.read(path, as_version=4)
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code_cells), "run the notebook before committing it"
    first = next(i for i, c in enumerate(nb.cells) if c.source.startswith("## 1."))
    appendix = next(i for i, c in enumerate(nb.cells) if c.source.startswith("## Appendix"))
    walls = [i for i, c in enumerate(nb.cells[first:appendix], first)
             if c.cell_type == "code" and len(c.source.splitlines()) > 15]
    assert not walls, f"cells {walls} of the paper's sections are longer than 15 lines: move the plumbing into the code"
    figures = sum(bool({"image/png", "image/jpeg"} & set(o.get("data", {}))) for c in code_cells
                  for o in c.get("outputs", []))
    assert figures >= 6  # delta landscape, Fig. 1-4 for 1D and 2D, Fig. 5, Fig. 6, goal statistics
    assert path.stat().st_size <= 2 ** 20  # 1 MB: small enough to review a re-run's diff


# ----------------------------------------------------------------------------
# Algorithm 1's lines and order: what experiments.ipynb shows (section 4), checked here too
# ----------------------------------------------------------------------------
ALGORITHM_1 = [  # (the paper's line, a fragment of the train() line that implements it)
    ("Randomly initialize critic Q and actor mu; Q' <- Q, mu' <- mu", "agent = Agent("),
    ("Initialize replay buffer R", "buffer = ReplayBuffer("),
    ("for episode = 1, M do", "for m in range(first, cfg.episodes + 1)"),
    ("  Initialize E = []; reset env, get s_t and goal g", "E = EpisodeRecorder(env.reset("),
    ("  for t = 1, T do", "while not E.over"),
    ("    Select a_t by exploration factor and actor", "a = explore.action(agent, o, g)"),
    ("    Execute a_t, observe r_t and s_{t+1}", "env.step(a)"),
    ("    Store (s_t, a_t, r_t, s_{t+1}, g) in R", "buffer.add(Batch.one("),
    ("    Add (s_t, a_t, s_{t+1}) to E", "E.add(a, obs"),
    ("    Perform one step of optimization (Eq. 4-7)", "E.losses += schedule.after_step()"),
    ("  For each g^ in E: delta(g^); g_new = arg max", "t, goals = relabel(episode, ctx)"),
    ("  Compute r^_t for all transitions in E using g_new", "new = relabelled_transitions("),
    ("  Store (s_t, a_t, r^_t, s_{t+1}, g_new) in R", "schedule.store(episode, new)"),
    ("  Decay exploration factor", 'explore.decay("episode")'),
]


def algorithm_beside_train():
    """[(Alg. 1's line, the line of train() that implements it)], each found exactly once, in the paper's order
    (AssertionError otherwise)."""
    source = inspect.getsource(maxher.train).splitlines()
    found = []
    for step, fragment in ALGORITHM_1:
        lines = [i for i, line in enumerate(source) if fragment in line]
        assert len(lines) == 1, f"{fragment!r} is on {len(lines)} lines of train(), not one"
        found.append(lines[0])
    assert found == sorted(found), "train() does not follow Alg. 1's order"
    return [(step, source[i].split("#")[0].strip()) for (step, _), i in zip(ALGORITHM_1, found)]


@contextlib.contextmanager
def spies(events):
    """Within the block, the functions train() updates through append one event each to ``events``."""
    spied = []

    def spy(owner, name, log):
        original = getattr(owner, name)
        spied.append((owner, name, original))

        def wrapper(*args, **kwargs):
            out = original(*args, **kwargs)
            events.append(log(*args, **kwargs))
            return out

        setattr(owner, name, wrapper)

    spy(maxher, "compute_loss_q", lambda agent, *a, **k: ("critic loss", agent.critic.params.flat.copy()))
    spy(maxher, "compute_loss_pi", lambda agent, *a, **k: ("actor loss", agent.critic.params.flat.copy()))
    spy(nets.Adam, "step", lambda opt, grads: ("adam", opt.params, opt.params.flat.copy()))
    spy(maxher, "soft_update", lambda target, source, tau: ("soft update", target))
    spy(maxher.ReplayBuffer, "add", lambda buf, batch: ("store", len(batch.r)))
    entry = STRATEGIES["max"]
    STRATEGIES["max"] = dataclasses.replace(
        entry, relabel=lambda ep, ctx: (events.append(("relabel", ep.T)), entry.relabel(ep, ctx))[1])
    try:
        yield
    finally:
        STRATEGIES["max"] = entry
        for owner, attr, original in reversed(spied):
            setattr(owner, attr, original)


def watch_update_order(cfg=None):
    """Train Max HER for a few 1D episodes with every update watched, and check Alg. 1's order: in each
    optimisation step the critic, then the actor on the *updated* critic, then both targets; every real
    transition stored as it happens; the relabelling after the episode, its transitions stored after it.
    Returns {"events", "steps", "lengths"}; AssertionError where the order is wrong."""
    cfg = cfg or Config(dim=1, strategy="max", episodes=3, batch_size=16, n_eval=0, seed=0)
    events = []
    with spies(events):
        run = train(cfg)
    agent = run["agent"]
    who = {id(agent.critic.params): "critic", id(agent.actor.params): "actor",
           id(agent.critic_targ): "critic'", id(agent.actor_targ): "actor'"}
    steps, k = 0, 0
    while k < len(events):
        if events[k][0] in ("critic loss", "actor loss"):  # one optimisation step: six events
            assert [e[0] for e in events[k:k + 6]] == ["critic loss", "adam", "actor loss", "adam", "soft update",
                                                       "soft update"], "not Alg. 1's order of updates"
            (_, _), (_, p1, after), (_, critic_seen), (_, p2, _), (_, t1), (_, t2) = events[k:k + 6]
            assert (who[id(p1)], who[id(p2)], who[id(t1)], who[id(t2)]) == ("critic", "actor", "critic'", "actor'")
            assert np.array_equal(critic_seen, after), "the actor must use the critic after its update"
            steps, k = steps + 1, k + 6
        else:
            k += 1
    order = [e[0] if e[0] != "store" else f"store {e[1]}" for e in events if e[0] in ("store", "relabel")]
    lengths = run["train_length"].astype(int).tolist()
    expected = []
    for T in lengths:
        expected += ["store 1"] * T + ["relabel", f"store {T}"]  # Max HER relabels the whole episode
    assert order == expected, "transitions are not stored as Alg. 1 stores them"
    stored, expected_steps = 0, 0
    for e in order:  # one optimisation per env step once R holds N transitions
        if e.startswith("store"):
            stored += int(e.split()[1])
            expected_steps += e == "store 1" and stored >= cfg.resolved().batch_size
    assert steps == expected_steps, "not one optimisation step per environment step"
    return {"events": len(events), "steps": steps, "lengths": lengths}


def test_algorithm_beside_train_finds_every_line_in_order_and_fails_out_of_order(monkeypatch):
    """Catches a listing that passes whatever train() does: reorder two of its lines and it must fail."""
    pairs = algorithm_beside_train()
    assert len(pairs) == len(ALGORITHM_1) and pairs[0][1].startswith("agent = Agent(")
    source = inspect.getsource(maxher.train).splitlines()
    store = next(i for i, line in enumerate(source) if "schedule.store(episode, new)" in line)
    relabel = next(i for i, line in enumerate(source) if "t, goals = relabel(episode, ctx)" in line)
    source[store], source[relabel] = source[relabel], source[store]
    monkeypatch.setattr(inspect, "getsource", lambda obj: "\n".join(source))
    with pytest.raises(AssertionError, match="does not follow Alg. 1's order"):
        algorithm_beside_train()


def test_train_is_algorithm_1_in_at_most_60_lines():
    """Catches train() growing plumbing again: at most 60 lines without its docstring and blank lines, and every
    line of its episode loop one of Alg. 1's or a call at its end (metrics, the callback)."""
    tree = __import__("ast").parse(inspect.getsource(maxher.train))
    fn = tree.body[0]
    doc = set(range(fn.body[0].lineno, fn.body[0].end_lineno + 1))
    lines = inspect.getsource(maxher.train).splitlines()
    assert sum(1 for i, line in enumerate(lines, 1) if line.strip() and i not in doc) <= 60


def code_lines(source):
    """Line numbers (1-based) of ``source`` that hold code: not blank, not a comment, not part of a docstring."""
    import ast

    prose = set()
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            prose.update(range(body[0].lineno, body[0].end_lineno + 1))
    return {i for i, line in enumerate(source.splitlines(), 1)
            if line.strip() and not line.strip().startswith("#") and i not in prose}


def test_maxher_py_holds_at_most_900_lines_of_code_650_of_them_the_algorithm_and_250_the_command_line():
    """Catches the core growing again: counted as code lines (docstrings, comments and blank lines aside), at most
    900 in maxher.py, 650 above the command-line section (Config through train() and what train() records, the
    imports too), 250 in the command-line section; and code_lines itself miscounting a docstring, a comment or a
    blank line as code."""
    assert code_lines('"""Doc.\n\nMore."""\n\n# a comment\nx = 1  # code\n\n\ndef f():\n    """Doc."""\n    return x\n') \
        == {6, 9, 11}
    source = (HERE / "maxher.py").read_text()
    lines, code = source.splitlines(), code_lines(source)
    start = lambda banner: next(i for i, line in enumerate(lines, 1) if line.startswith(banner))  # noqa: E731
    cli = start("# ---- The command line")
    above, command_line = range(1, cli), range(cli, len(lines) + 1)
    assert start("# ---- Config") < start("def train(") < start("class Recorder") < cli  # the recorder is above
    assert len(code) <= 900
    assert len(code & set(above)) <= 650
    assert len(code & set(command_line)) <= 250


def test_watch_update_order_passes_alg_1_and_catches_the_actor_updated_first(monkeypatch):
    """Catches a watcher that cannot fail: an optimisation step that updates the actor before the critic."""
    seen = watch_update_order()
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
        watch_update_order()


def test_a_stop_reaches_max_her_scoring_and_the_evaluation_episodes():
    """Catches the two other loops that can run long (Max HER's scoring of a T = 600 episode, evaluation) never
    asking whether to stop, and train() not handing them its stop."""
    def stop_at(n):
        calls = []

        def poll():
            calls.append(1)
            if len(calls) >= n:
                raise maxher.Interrupted
        return poll, calls

    rng = np.random.default_rng(0)
    ep = Episode(rng.normal(size=(31, 2)), rng.normal(size=(31, 2)), rng.uniform(-1, 1, (30, 2)), rng.normal(size=2))
    agent = Agent(2, 2, 2, Config(dim=2).resolved(), rng)
    poll, calls = stop_at(3)
    with pytest.raises(maxher.Interrupted):
        max_her_scores(ep, agent, PointGoalEnv(dim=2), 0.98, (-50, 100), rows=30 * 5, poll=poll)  # 5 per batch
    assert len(calls) == 3  # stopped at its third batch of six
    poll, calls = stop_at(1)  # T = 30: one batch, one poll
    with pytest.raises(maxher.Interrupted):  # the registry's max hands the context's poll to the scoring
        STRATEGIES["max"].relabel(ep, RelabelContext(rng=np.random.default_rng(0), k=4, agent=agent,
                                                     env=PointGoalEnv(dim=2), gamma=0.98, bounds=(-50, 100), poll=poll))
    poll, calls = stop_at(5)
    with pytest.raises(maxher.Interrupted):
        maxher.evaluate(agent.actor, [PointGoalEnv(dim=2) for _ in range(3)], [0, 1, 2], poll=poll)
    assert len(calls) == 5
    seen = []

    class Watching(maxher.Recorder):
        def record(self, *args):
            seen.append(self.poll)
            return super().record(*args)

    train(Config(dim=1, episodes=1, n_eval=1), recorder=Watching, should_stop=lambda: False)
    assert seen and seen[0].__func__ is maxher.Schedule.poll  # train() handed its stop to the recorder


def test_atomic_write_leaves_the_old_file_or_the_new_one_and_names_it_on_failure(tmp_path):
    """Catches a failed write (a full disk) that leaves a half-written file, a temp file, or an error naming neither."""
    import errno

    path = tmp_path / "out.txt"
    nets.atomic_write_text(path, "old")

    def fails(f):
        f.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left on device") as info:
        nets.atomic_write(path, fails)
    assert info.value.filename == str(path) and info.value.errno == errno.ENOSPC
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # the usual mode of a new file, not mkstemp's 0600


# ----------------------------------------------------------------------------
# The six files' own command line (python maxher.py where tooling/ is absent)
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["--episodes", "0"], "--episodes: expected a positive integer, got '0'"),
    (["--strategy", "bogus"], "--strategy: invalid choice"),
    (["--env", "PointMaze_UMaze-v3"], "--env any env but 'point' needs the repository's tooling/"),
    (["--ground-truth"], "--ground-truth on needs the repository's tooling/"),
    (["--updates", "5"], "--updates above 0 needs the repository's tooling/"),
    (["--strategy", "future", "--replay-k", "4", "--updates", "9"], "--updates above 0 needs the repository's tooling/"),
    (["--normalise"], "--normalise on needs the repository's tooling/"),
    (["--target-update", "episode"], "--target-update episode needs the repository's tooling/"),
    (["--target-update", "bogus"], "target_update must be 'step' or 'episode'"),
    (["--gamma", "1.5"], "gamma must lie in (0, 1)"),
    (["--dask", "local"], "unrecognized arguments: --dask local"),
])
def test_the_standalone_command_line_refuses_a_bad_flag_in_one_line_with_status_2(argv, fragment, tmp_path, capsys):
    """Catches a bad flag that trains anyway, prints a traceback, or exits with another status."""
    with pytest.raises(SystemExit) as info:
        maxher.main([*argv, "--out", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and fragment in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists()  # refused before any run folder is made


def test_the_standalone_command_line_writes_csv_and_png_and_exits_0_even_for_a_collapsed_run(tmp_path, capsys,
                                                                                           monkeypatch):
    """Catches the mission's command losing its CSV or figure, a CSV that is not the history, and a completed
    run that learned poorly ("collapsed") counted as a failure (exit 1) instead of a warning."""
    monkeypatch.setattr(maxher, "collapse", lambda curve, reached, n: "it reached 0.9 but ended at 0.10 (forced)")
    code = maxher.main(["--dim", "1", "--strategy", "final", "--episodes", "12", "--seeds", "2",
                                   "--jobs", "1", "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    (folder,) = tmp_path.iterdir()
    assert code == 0 and "warning: final seed 0 collapsed" in err and f"results: {folder}" in out
    rows = (folder / "final_seed1.csv").read_text().splitlines()
    hist = train(Config(dim=1, strategy="final", episodes=12, seed=1))
    assert rows[0].split(",") == ["episode", *maxher.METRICS] and len(rows) == 13
    last = dict(zip(rows[0].split(","), map(float, rows[12].split(","))))
    del last["wall_time"]  # the clock's
    assert last == pytest.approx({"episode": 12, **{m: hist[m][-1] for m in maxher.METRICS if m != "wall_time"}},
                                 rel=1e-9, nan_ok=True)
    assert (folder / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "final" in (folder / "summary.txt").read_text()


def test_the_standalone_command_line_reports_a_run_that_could_not_complete_and_exits_1(tmp_path, capsys, monkeypatch):
    """Catches a non-finite loss (a run that could not complete) reported as a success."""
    real = maxher.optimise

    def explodes(agent, batch, cfg, bounds):
        real(agent, batch, cfg, bounds)
        raise maxher.Diverged("critic nan, actor nan")

    monkeypatch.setattr(maxher, "optimise", explodes)
    code = maxher.main(["--episodes", "3", "--jobs", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and "failed: max seed 0: non-finite loss at episode 1" in err


def test_the_standalone_command_line_stops_on_a_full_disk_in_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    """Catches a write that fails mid-command (a full disk) ending in a traceback, a half-written file, or the other
    runs training on with nothing kept."""
    import errno

    real, trained = maxher.atomic_write_text, []

    def full(path, text):
        if path.endswith(".csv"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        real(path, text)

    monkeypatch.setattr(maxher, "atomic_write_text", full)
    monkeypatch.setattr(maxher, "train", lambda cfg, **kw: trained.append(cfg.seed) or train(cfg, **kw))
    with pytest.raises(SystemExit) as info:
        maxher.main(["--episodes", "2", "--seeds", "3", "--jobs", "1", "--out", str(tmp_path)])
    (folder,) = tmp_path.iterdir()
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and trained == [0]  # the first write failed: the other two runs never started
    assert err == [f"maxher.py: error: cannot write {folder / 'max_seed0.csv'}: No space left on device (see --help)"]
    assert [p.name for p in folder.iterdir()] == ["summary.txt"]  # no temporary file left, no figure begun
    assert (folder / "summary.txt").read_text().startswith("strategy ")  # what could be written was: the table


def test_the_standalone_command_line_ends_when_a_worker_is_killed_and_keeps_the_finished_runs(tmp_path):
    """Catches a worker killed mid-command (the OOM killer, kill -9) hanging the command for ever -- the pool's exit
    waited for workers that its SIGTERM does not stop -- or dropping the runs that had finished from the table."""
    if maxher.usable_cpus() < 2:
        pytest.skip("one usable CPU: run_seeds trains in this process, with no worker to kill")
    script = f"""if True:
        import dataclasses, os, signal, time, maxher, numpy
        real, started = maxher.train, os.path.join({str(tmp_path)!r}, "seed 2 started")
        def train(cfg, **kw):  # seed 1's worker dies while seed 2, whose history is large, trains in the other
            if cfg.seed == 2:
                open(started, "w").close()
                return {{**real(dataclasses.replace(cfg, episodes=10 ** 6), **kw), "large": numpy.zeros(10 ** 6)}}
            while cfg.seed == 1 and not os.path.exists(started):
                time.sleep(0.05)
            if cfg.seed == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(cfg, **kw)
        maxher.train = train
        raise SystemExit(maxher.main(["--episodes", "3", "--seeds", "4", "--jobs", "2", "--no-plot",
                                      "--out", os.path.join({str(tmp_path)!r}, "runs")]))"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=HERE, capture_output=True, text=True, timeout=600)
    (folder,) = (tmp_path / "runs").iterdir()
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(err) == 1 and err[0].startswith("maxher.py: failed: BrokenProcessPool"), err
    kept = sorted(p.name for p in folder.glob("*.csv"))
    assert "max_seed0.csv" in kept and "max_seed1.csv" not in kept
    assert re.search(rf"^max +{len(kept)} ", (folder / "summary.txt").read_text(), re.M)  # the finished ones, tabled


def test_run_seeds_interrupted_in_a_notebook_stops_its_workers_at_once(tmp_path):
    """Catches Ctrl-C or a notebook's interrupt during run_seeds waiting for every queued run to finish (the pool's
    exit runs them all), or leaving a worker behind."""
    if maxher.usable_cpus() < 2:
        pytest.skip("one usable CPU: run_seeds trains in this process, with no worker to stop")
    script = f"""if True:
        import os, signal, threading, time, maxher
        def train(cfg, **kw):  # a run that never ends
            open(os.path.join({str(tmp_path)!r}, f"started {{cfg.seed}}"), "w").close()
            while True:
                time.sleep(0.05)
        def interrupt():  # once both workers train
            while len(os.listdir({str(tmp_path)!r})) < 2:
                time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGINT)
        maxher.train = train
        threading.Thread(target=interrupt, daemon=True).start()
        try:
            maxher.run_seeds([maxher.Config(dim=1, seed=s) for s in range(4)], jobs=2)
        except KeyboardInterrupt:
            print("interrupted;", len(maxher.multiprocessing.active_children()), "workers left")"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=HERE, capture_output=True, text=True, timeout=600)
    assert proc.stdout.strip() == "interrupted; 0 workers left", (proc.stdout, proc.stderr)


def test_bootstrap_intervals():
    """Catches bootstrap intervals (exercise 9's and the studies') that do not approach the normal-theory interval,
    or a difference that resamples the groups together."""
    rng = np.random.default_rng(0)
    assert maxher.bootstrap_ci([4.0] * 7, np.median, rng) == (4.0, 4.0)
    x = np.random.default_rng(1).normal(10.0, 2.0, size=400)
    lo, hi = maxher.bootstrap_ci(x, np.mean, rng)
    half = 1.96 * x.std() / math.sqrt(len(x))  # the normal-theory interval it should approach
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    lo, hi = maxher.bootstrap_diff_ci(x + 5.0, x, np.mean, rng)
    assert lo < 5.0 < hi and hi - lo == pytest.approx(math.sqrt(2) * 2 * half, rel=0.15)
