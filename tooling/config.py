"""The repository's config: maxher.Config plus the fields of what extends the paper (docs/reference.md).

    RunConfig(env="PointMaze_UMaze-v3", ...)    every field of maxher.Config, then these, in this order:
        env, continuing                         other tasks: a Gymnasium goal env by name (tooling/gymgoal.py)
        alpha                                   max-soft's exponent (tooling/variants.py)
        action_l2 ... dtype                     OpenAI baselines' recipe (tooling/recipe.py)
        ground_truth                            the critic against the closed-form Q* (tooling/record.py)
    TASK_DEFAULTS                               what None means, for the paper's tasks, "gym" and "fetch"

A run folder's config.json holds a RunConfig: the 27 fields of the paper's, then these 12.  With every field here at
its default (or off) a RunConfig trains the numbers of the same maxher.Config.
"""

from dataclasses import dataclass

import maxher
import tooling.variants  # noqa: F401  (registers the strategies beyond the paper, which RunConfig accepts)
from maxher import _field, require
from tooling import recipe
from tooling.record import RunRecorder

# The recipe off (the paper's tasks, and Gymnasium envs such as PointMaze); "fetch" is for Gymnasium-Robotics' Fetch
# envs (50 steps), which take OpenAI baselines' HER recipe (docs/reference.md).  "gym": max_steps None keeps the env's
# own time limit (300 for PointMaze_UMaze-v3) (studies/README.md, "On a real benchmark" and "Fetch").
RECIPE_OFF = dict(action_l2=0.0, action_noise=0.0, normalise=False, updates=0, target_update="step", replay_k=0,
                  dtype="float64")
TASK_DEFAULTS = {
    1: {**maxher.TASK_DEFAULTS[1], **RECIPE_OFF},
    2: {**maxher.TASK_DEFAULTS[2], **RECIPE_OFF},
    "gym": dict(episodes=300, hidden=64, depth=2, max_steps=None, lr_critic=1e-3, batch_size=128, eps_start=1.0,
                eps_min=0.2, eval_every=5, **RECIPE_OFF),
    "fetch": dict(episodes=200, hidden=256, depth=3, max_steps=None, lr_critic=1e-3, batch_size=256, eps_start=0.3,
                  eps_min=0.3, eval_every=5, action_l2=1.0, action_noise=0.2, normalise=True, updates=20,
                  target_update="episode", replay_k=4, dtype="float32"),
}
WHERE = {1: "dim 1", 2: "dim 2", "gym": "other --env", "fetch": "--env Fetch*"}  # the tasks, as --help names them
OFF_AT_ZERO = ("updates", "replay_k")  # the counts among the fields for which 0 means "not used"
MAX_UPDATES = 10_000  # optimisation steps after an episode: a bound on what a typo of --updates can cost


@dataclass(frozen=True)
class RunConfig(maxher.Config):
    """maxher.Config and the repository's fields (after the paper's, in this order).  ``None`` means "the default for
    this task" (TASK_DEFAULTS)."""

    env: str = _field("point", "'point': the paper's task of --dim, or a Gymnasium goal env id (requirements-extra)")
    continuing: bool = _field(True, "maze envs: Gymnasium-Robotics' continuing_task, no termination on success")
    alpha: float = _field(1.0, "max-soft: P(goal) proportional to delta(goal)^alpha (0: episode; large: max)")
    action_l2: float = _field(None, "actor penalty action_l2 * mean(a^2) (OpenAI baselines' HER: 1)")
    action_noise: float = _field(None, "Gaussian action noise, std in half-widths of the action range (baselines: 0.2)")
    normalise: bool = _field(None, "actor and critic see s and g as running z-scores within +-norm_clip (baselines)")
    norm_clip: float = _field(5.0, "clip of the normalised observation and goal (OpenAI baselines' HER: 5)")
    updates: int = _field(None, "optimisation steps after each episode, instead of one per env step (0: Alg. 1)")
    target_update: str = _field(None, "Eq. (7) after every optimisation 'step' (Alg. 1), or once per 'episode'")
    replay_k: int = _field(None, "future only: goals drawn at minibatch time with P 1 - 1/(1 + replay_k); 0: stored")
    dtype: str = _field(None, "the networks' numbers (parameters, activations, gradients, Adam): float64 or float32")
    ground_truth: bool = _field(False, "measure the critic against the optimal Q* at each snapshot")

    recorder = RunRecorder  # what train() records with: any goal env, and the ground truth

    @property
    def recipe(self):
        """OpenAI baselines' recipe (tooling/recipe.py), which train() calls, where this config asks for any of it."""
        return recipe.Baselines if recipe.wanted(self) else None

    def __post_init__(self):
        require((self.env == "point" or isinstance(self.env, str) and self.env.strip() == self.env != "",
                 f"env must be 'point' or a Gymnasium env id, got {self.env!r}"))
        super().__post_init__()  # the paper's fields, and every field's type
        check_run_config(self)

    @property
    def task(self):
        """The key of TASK_DEFAULTS for this config: 1, 2 (the paper's tasks), "fetch" or "gym"."""
        return self.dim if self.env == "point" else "fetch" if self.env.startswith("Fetch") else "gym"

    def defaults(self):
        """What ``None`` means for each field that may be None, in this config's task (replay_k is future's alone)."""
        return {**TASK_DEFAULTS[self.task], **({} if self.strategy == "future" else {"replay_k": 0})}

    def make_env(self):
        """The paper's task, or a Gymnasium env by name (tooling/gymgoal.py, the optional extra)."""
        if self.env == "point":
            return super().make_env()
        from tooling import gymgoal  # imports Gymnasium-Robotics only now

        cfg = self.resolved()
        return gymgoal.make(cfg.env, cfg.max_steps, cfg.continuing, cfg.gamma)


def check_run_config(cfg):
    """ValueError naming the first of the repository's fields whose value is out of range."""
    value = {**cfg.defaults(), **{k: getattr(cfg, k) for k in RECIPE_OFF if getattr(cfg, k) is not None}}
    require(
        (cfg.alpha >= 0, "alpha must be non-negative"),
        (0 <= value["action_l2"] <= 1e3, "action_l2 must lie in [0, 1000] (OpenAI baselines' HER: 1)"),
        (0 <= value["action_noise"] <= 10, "action_noise must lie in [0, 10] half-widths of the action range (OpenAI "
         "baselines' HER: 0.2; past about 3 every action is clipped to the box anyway)"),
        (cfg.norm_clip > 0, "norm_clip must be positive"),
        (0 <= value["updates"] <= MAX_UPDATES, f"updates must lie in [0, {MAX_UPDATES:,}] per episode (0: one "
         "optimisation step per environment step; at Fetch's size a step takes about 30 ms, so the bound is about "
         "5 minutes an episode)"),
        (value["target_update"] in ("step", "episode"), "target_update must be 'step' or 'episode'"),
        (value["dtype"] in ("float64", "float32"), f"dtype must be 'float64' or 'float32', got {value['dtype']!r}"),
        (value["replay_k"] >= 0, "replay_k must be non-negative (0: future stores its k goals, as the paper)"),
        (not value["replay_k"] or cfg.strategy == "future", "replay_k draws future's goals at minibatch time: it "
         f"needs strategy 'future', not {cfg.strategy!r}"),
        (not value["replay_k"] or value["updates"], "replay_k needs updates > 0: goals are drawn from whole "
         "episodes, so the optimisation steps come after each episode"))


def task_help():
    """{where: defaults} of every task, for maxher.config_flags' help."""
    return {WHERE[task]: defaults for task, defaults in TASK_DEFAULTS.items()}

