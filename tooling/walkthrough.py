"""What experiments.ipynb calls to watch the code at work: each is one call and one sentence there.

    algorithm_beside_train()          every line of Algorithm 1 beside the line of train() that implements it
    watch_update_order(cfg)           a real run watched call by call: the order of Alg. 1's updates
    probe_max_her(dim, seeds, ...)    which goals Max HER picks, and how stale its scores get

None of it is the algorithm: it reads maxher.py's source, or wraps its functions for one run and
puts them back.
"""

import contextlib
import dataclasses
import inspect

import numpy as np

import maxher
import nets
from maxher import STRATEGIES, Config, max_her_scores, train

ALGORITHM_1 = [  # (the paper's line, a fragment of the train() line that implements it)
    ("Randomly initialize critic Q and actor mu; Q' <- Q, mu' <- mu", "agent = Agent("),
    ("Initialize replay buffer R", "buffer = ReplayBuffer("),
    ("for episode = 1, M do", "for episode in range(1, cfg.episodes + 1)"),
    ("  Initialize E = []; reset env, get s_t and goal g", "E = EpisodeRecorder(env.reset("),
    ("  for t = 1, T do", "while not E.over"),
    ("    Select a_t by exploration factor and actor", "a = explore.action(agent, o, g)"),
    ("    Execute a_t, observe r_t and s_{t+1}", "env.step(a)"),
    ("    Store (s_t, a_t, r_t, s_{t+1}, g) in R", "buffer.add(Batch.one("),
    ("    Add (s_t, a_t, s_{t+1}) to E", "E.add(a, obs"),
    ("    Perform one step of optimization (Eq. 4-7)", "E.losses.append(optimise(agent, buffer.sample("),
    ("  For each g^ in E: delta(g^); g_new = arg max", "t, goals = relabel(ep, ctx)"),
    ("  Compute r^_t for all transitions in E using g_new", "new = relabelled_transitions("),
    ("  Store (s_t, a_t, r^_t, s_{t+1}, g_new) in R", "buffer.add(new)"),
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


def probe_max_her(dim, seeds, episodes):
    """Train Max HER on each seed and record, for every episode, which goal it picked and how stale its scores
    get: the pick's time j/T in its episode and its kind (first, middle, wall, last state), its distance to the
    true goal and to the start, whether the episode reached its goal, and, from the second episode on, the
    Spearman rho between the previous episode's scores and the same episode scored again by the newer critic,
    and whether the arg max stayed.  The runs are the study's own (the probe only reads)."""
    from studies.sweep import spearman

    records = []
    for seed in seeds:
        previous = {}

        def relabel_max_probe(ep, ctx):
            g_new, delta = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
            j = int(np.argmax(delta)) + 1
            box = ctx.env.observation_space["achieved_goal"]
            kind = ("first" if j == 1 else "last" if j == ep.T else
                    "wall" if np.any(np.isin(ep.ag[j], [box.low[0], box.high[0]])) else "middle")
            rec = {"seed": seed, "time": j / ep.T, "kind": kind, "to goal": float(np.linalg.norm(ep.ag[j] - ep.goal)),
                   "from start": float(np.linalg.norm(ep.ag[j] - ep.ag[0])),
                   "reached": bool(ctx.env.compute_terminated(ep.ag[-1], ep.goal, {}))}
            if previous:  # the previous episode, scored again by today's critic
                _, again = max_her_scores(previous["ep"], ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal,
                                          ctx.critic)
                rec["rho"] = spearman(previous["delta"], again)
                rec["same pick"] = int(np.argmax(again)) == int(np.argmax(previous["delta"]))
            previous.update(ep=ep, delta=delta)
            records.append(rec)
            return np.arange(ep.T), np.repeat(g_new[None], ep.T, axis=0)

        STRATEGIES["max-probe"] = dataclasses.replace(STRATEGIES["max"], relabel=relabel_max_probe)
        try:
            train(Config(dim=dim, strategy="max-probe", seed=seed, episodes=episodes, n_eval=0))
        finally:
            del STRATEGIES["max-probe"]
    return records
