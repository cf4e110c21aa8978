"""The learner's configuration (:class:`VM3ACConfig`), MASAC's, and presets per env family."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from infomarl.policies.networks import ACTION_INPUTS, LATENT_INPUTS

__all__ = ["VM3ACConfig", "masac_config", "preset", "PRESETS", "MI_BOUNDS", "LATENTS",
           "LATENT_INPUTS", "ACTION_INPUTS", "BOOTSTRAP_MODES", "ALGORITHMS", "MI_CROSS_GRADS",
           "LEARNERS"]

BOOTSTRAP_MODES = ("auto", "truncation", "termination")
MI_BOUNDS = ("paper", "marginal")
LATENTS = ("gaussian", "categorical")
ALGORITHMS = ("vm3ac", "masac", "maddpg")
MI_CROSS_GRADS = ("exact", "score")
LEARNERS = ("soft", "maddpg")


def _int(name, v, low):
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
        kind = "a positive" if low == 1 else "a non-negative"
        raise ValueError(f"`{name}` must be {kind} integer, got {v!r}")


def _widths(name, value) -> tuple[int, ...]:
    try:
        widths = tuple(value)
    except TypeError:
        widths = None
    if not widths or any(isinstance(h, bool) or not isinstance(h, int | np.integer) or h <= 0
                         for h in widths):
        raise ValueError(f"`{name}` must be a non-empty tuple of positive widths, got "
                         f"{value!r}")
    if len(set(widths)) != 1:
        raise ValueError(f"`{name}` widths must be equal, got {value!r}")
    return tuple(int(h) for h in widths)


def _positive(name, v):
    if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"`{name}` must be a finite positive number, got {v!r}")


@dataclass(frozen=True)
class VM3ACConfig:
    """Hyperparameters of a VM3-AC (or MASAC) run; validated on construction.

    Attributes:
        total_steps: environment transitions of the run, summed over the ``num_envs`` envs
            (rounded up to whole chunks).
        num_envs: environments stepped in parallel (1 for a PettingZoo host env).
        steps_per_chunk: iterations per jitted chunk (one iteration = one step of every env
            plus ``updates_per_step`` updates); the progress bar's and checkpoints' grain.
        updates_per_step: gradient updates per iteration (the update-to-data ratio is
            ``updates_per_step / num_envs``).
        actor_every: the actors and q learn on every ``actor_every``-th update (the critic on
            every one: a critic faster than the actor).
        q_steps: variational-q updates per actor update (a q that lags the actors lets
            ``E log q`` pull them to deterministic actions, where the MI bound is stuck at 0).
        buffer_size: replay capacity (transitions; FIFO).
        batch_size: transitions per gradient update.
        learning_starts: transitions collected with uniform random actions before learning.
        gamma: discount.
        tau: Polyak rate of the target critics (``optax.incremental_update``).
        actor_lr, critic_lr, q_lr, alpha_lr: Adam learning rates (actors, critics,
            variational q, log temperature).
        max_grad_norm: global-norm gradient clipping.
        alpha: the (initial) entropy temperature, the same for VM3-AC and MASAC.
        learn_alpha: tune ``alpha`` toward ``target_entropy``.
        target_entropy: per-agent entropy target (nats); ``None``: ``-d`` for continuous
            actions of length ``d``, ``0.2 log n`` for ``n`` discrete options (low enough that
            the temperature does not swamp ``beta_mi``).
        reward_scale: rewards are multiplied by this before learning (metrics stay in the
            env's units), so that ``beta_mi x MI`` can be sized against the reward gaps.
        beta_mi: weight of the MI bound (>= 0; 0 turns it off); the only difference between
            VM3-AC and MASAC besides the latent.
        beta_mi_end: ``None`` (a constant ``beta_mi``) or the weight reached at the end of the
            run, linearly over the updates (over the updates after the warm-up when
            ``mi_warmup_updates > 0``).
        mi_warmup_updates: a reward-free MI warm-up: for the first ``mi_warmup_updates``
            gradient updates after ``learning_starts`` the actors ascend only the MI bound
            plus ``mi_warmup_alpha`` times their entropy (the critic's value is left out of
            the actor's objective, and without it only the ratio of the two weights
            matters; the critic and the variational q still learn from the replay data, the
            temperature is not tuned). The latent values then stand for different
            coordinated joint actions; the reward learning that follows starts from them,
            and the critic picks ``z*`` among them (an equilibrium-selection device: on the
            climbing game independent soft policies end at the sub-optimal (1, 1) whatever
            the regulariser). ``beta_mi`` (annealed to ``beta_mi_end``) applies after the
            warm-up, and may be 0 there: a small one keeps the modes apart while they
            learn; a large one (1, annealed to 0) holds modes that are no equilibrium
            (penalty k = -10: 12/16 seeds optimal at z* against 16/16 with 0.1); 0 lets
            the climbing game's modes drift towards (1, 2) (6/16 against 8/16). 0 (the
            dataclass default): no warm-up, the published method; the matrix preset uses
            1000 of its 3000 updates. Needs a latent (not MASAC).
        mi_warmup_alpha: the actors' entropy temperature during the warm-up (``alpha``
            afterwards). Small but not the run's ``alpha``: near uniform policies the
            actions' MI is of fourth order in the policies' deviation from uniform and the
            entropy bonus of second order, so with the run's temperature the uniform
            policies are a local maximum and the warm-up never leaves them (climbing, alpha
            0.1, beta 1: I(a^0; a^1) = 0.00 nats after 1000 updates, 0/16 seeds optimal;
            0.01: 0.70 nats, 9/16; 0.03: 0.43 nats, 6/16). Either way the per-latent
            policies end the warm-up nearly deterministic.
        mi_bound: ``"marginal"`` (default; ``H(a^j | s)`` over the latent mixture plus
            ``E log q``: a lower bound on the actions' MI) or ``"paper"`` (``H(a^j | s, z)``
            plus ``E log q``, as published; never positive).
        latent: ``"gaussian"`` (``z ~ N(0, I_latent_dim)``) or ``"categorical"`` (``z``
            uniform over ``num_latents`` values, fed one-hot).
        latent_dim: length of a Gaussian ``z`` (0: no latent, MASAC).
        num_latents: values of a categorical ``z`` (>= 2).
        mixture_size: ``K`` extra latent draws of the marginal ``H(a^j | s)`` (Gaussian
            latents; a categorical latent's marginal is exact over its values).
        latent_input: how ``z`` enters the actors (see
            :class:`~infomarl.policies.networks.Actor`): ``"concat"`` (default; ``z`` is an
            input of the actor MLP, so every latent of the marginal bound's mixture costs a
            whole actor pass, forward and backward) or ``"bilinear"`` (a latent-free trunk
            over the observation, computed once per transition and agent, and a head
            ``c(h) + T(h) z`` affine in ``z`` with coefficients linear in the trunk's
            features ``h``: a mixture latent costs one ``[out, z_size]`` product).
        hidden: hidden widths of every network (one width, repeated).
        q_hidden: hidden widths of the variational ``q`` networks; ``None``: ``hidden``.
            ``q`` only has to approximate ``p(a^j | a^{-j}, s)`` (any ``q`` gives a valid
            lower bound), so it can be narrower than the critic (on a CPU the saving is
            small: see the benchmarks page).
        bootstrap: how episode ends are read: ``"termination"`` (no bootstrap),
            ``"truncation"`` (always bootstrap: pure time limits, as in JaxMARL's MPE), or
            ``"auto"``: bootstrap where the env says the end was a truncation (PettingZoo
            envs do), else termination.
        action_input: where the joint action enters the critics and the variational ``q``
            (:class:`~infomarl.policies.networks.Critic`): ``"first"`` (default; with the
            state, in the first layer) or ``"late"`` (after one state-only layer, as in
            DDPG's critic; needs two hidden layers). The discrete actor's exact expectation
            evaluates the critics at every agent's every option: late, each such variant
            costs the layers after the actions enter only.
        mi_cross_grad: how the discrete actor's gradient treats the terms of the *other*
            agents' ``log q^k(a^k | a^{-k}, s)`` that depend on agent ``j``'s action:
            ``"exact"`` (default; the expectation over agent ``j``'s every option, which
            evaluates every ``q^k`` at every ``(j, c)``: ``N^2 n`` variants per transition)
            or ``"score"`` (a score-function estimate ``grad log pi^j(a^j) (f_j - b_j)``
            at the sampled joint action, with ``f_j = sum_{k != j} log q^k`` and ``b_j``
            the leave-one-out mean of ``f_j`` over the batch: unbiased, ``N`` q passes).
            The own term ``log q^j(c | a^{-j})`` and every other term keep the exact
            expectation either way.
        share_actors: one actor network for all agents (parameter sharing), each agent's
            observation followed by its one-hot index; else one network per agent.
        obs_history: the actors see the last ``obs_history`` observations of their agent
            (oldest first, zeros before the episode's first step), stacked; 1: the current
            one only. Needs episodes longer than one step (not a one-step matrix game).
        n_step: the critic learns from ``n_step``-step returns
            ``sum_{i<n} gamma^i r_{t+i} + gamma^n V(s_{t+n})``, cut at the episode's end
            (bootstrapped there only where the end is a truncation); the transitions enter
            the replay ``n_step - 1`` steps late. 1: one-step targets.
        target_entropy_ratio: ``None`` (``target_entropy`` applies) or, for discrete
            actions, the per-agent entropy target ``ratio x log(legal actions)`` of each
            replayed state (its action mask): a unit with two legal actions is not asked
            for the entropy of ten. Overrides ``target_entropy``.
        normalize_reward: divide the rewards the learner sees by the running standard
            deviation of the discounted return (per env, over the steps collected so far;
            the scale is applied when a batch is replayed, so every batch uses one scale;
            metrics stay in the env's units). Multiplies with ``reward_scale``.
        learner: ``"soft"`` (VM3-AC and MASAC: soft actor-critic) or ``"maddpg"``
            (deterministic actors, :mod:`infomarl.policies.maddpg`; build it with
            :func:`~infomarl.policies.maddpg.maddpg_config`).
        gumbel_temperature: MADDPG, discrete actions: the temperature of the
            straight-through Gumbel-softmax of the actor update.
        exploration_noise: MADDPG, ``Box`` actions: the standard deviation of the Gaussian
            exploration noise (in the ``[-1, 1]`` action units).
        policy_reg: MADDPG: weight of the mean squared logits / pre-``tanh`` means in the
            actor loss.
    """

    total_steps: int = 10_000
    num_envs: int = 8
    steps_per_chunk: int = 100
    updates_per_step: int = 1
    actor_every: int = 1
    q_steps: int = 1
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_starts: int = 1_000
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    q_lr: float = 3e-4
    alpha_lr: float = 3e-4
    max_grad_norm: float = 10.0
    alpha: float = 0.2
    learn_alpha: bool = True
    target_entropy: float | None = None
    reward_scale: float = 1.0
    beta_mi: float = 0.1
    beta_mi_end: float | None = None
    mi_warmup_updates: int = 0
    mi_warmup_alpha: float = 0.01
    mi_bound: str = "marginal"
    latent: str = "gaussian"
    latent_dim: int = 8
    num_latents: int = 8
    mixture_size: int = 8
    latent_input: str = "concat"
    hidden: tuple[int, ...] = (64, 64)
    q_hidden: tuple[int, ...] | None = None
    bootstrap: str = "auto"
    action_input: str = "first"
    mi_cross_grad: str = "exact"
    share_actors: bool = False
    obs_history: int = 1
    n_step: int = 1
    target_entropy_ratio: float | None = None
    normalize_reward: bool = False
    learner: str = "soft"
    gumbel_temperature: float = 1.0
    exploration_noise: float = 0.1
    policy_reg: float = 1e-3

    def __post_init__(self):
        for name in ("total_steps", "num_envs", "steps_per_chunk", "updates_per_step",
                     "actor_every", "q_steps", "buffer_size", "batch_size", "mixture_size",
                     "obs_history", "n_step"):
            _int(name, getattr(self, name), 1)
        for name in ("learning_starts", "latent_dim", "mi_warmup_updates"):
            _int(name, getattr(self, name), 0)
        _int("num_latents", self.num_latents, 0)
        for name in ("actor_lr", "critic_lr", "q_lr", "alpha_lr", "max_grad_norm", "alpha",
                     "reward_scale"):
            _positive(name, getattr(self, name))
        if isinstance(self.beta_mi, bool) or not (isinstance(self.beta_mi, int | float)
                                                  and math.isfinite(self.beta_mi)
                                                  and self.beta_mi >= 0):
            raise ValueError(f"`beta_mi` must be finite and >= 0, got {self.beta_mi!r}")
        if self.beta_mi_end is not None and (
                isinstance(self.beta_mi_end, bool)
                or not isinstance(self.beta_mi_end, int | float)
                or not math.isfinite(self.beta_mi_end) or self.beta_mi_end < 0):
            raise ValueError(f"`beta_mi_end` must be None or finite and >= 0, got "
                             f"{self.beta_mi_end!r}")
        if isinstance(self.mi_warmup_alpha, bool) or not (
                isinstance(self.mi_warmup_alpha, int | float)
                and math.isfinite(self.mi_warmup_alpha) and self.mi_warmup_alpha >= 0):
            raise ValueError(f"`mi_warmup_alpha` must be finite and >= 0, got "
                             f"{self.mi_warmup_alpha!r}")
        if self.learning_updates == 0:
            raise ValueError(f"`total_steps` ({self.total_steps}, {self.num_chunks} chunks of "
                             f"{self.steps_per_chunk_total} transitions) is no longer than "
                             f"`learning_starts` ({self.learning_starts}): the run would end "
                             f"before its first gradient update")
        if self.mi_warmup_updates > 0:
            if self.z_size == 0:
                raise ValueError(f"`mi_warmup_updates` ({self.mi_warmup_updates}) needs a "
                                 f"latent (`latent_dim` > 0 or a categorical latent): "
                                 f"MASAC has no warm-up")
            if self.mi_warmup_updates >= self.learning_updates:
                raise ValueError(f"`mi_warmup_updates` ({self.mi_warmup_updates}) must be "
                                 f"fewer than the run's {self.learning_updates} gradient "
                                 f"updates after `learning_starts`")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"`gamma` must lie in [0, 1], got {self.gamma!r}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"`tau` must lie in (0, 1], got {self.tau!r}")
        if self.target_entropy is not None and not (
                isinstance(self.target_entropy, int | float)
                and math.isfinite(self.target_entropy)):
            raise ValueError(f"`target_entropy` must be finite or None, got "
                             f"{self.target_entropy!r}")
        object.__setattr__(self, "hidden", _widths("hidden", self.hidden))
        if self.q_hidden is not None:
            object.__setattr__(self, "q_hidden", _widths("q_hidden", self.q_hidden))
        if self.bootstrap not in BOOTSTRAP_MODES:
            raise ValueError(f"unknown `bootstrap` {self.bootstrap!r}; choose from "
                             f"{BOOTSTRAP_MODES}")
        if self.mi_bound not in MI_BOUNDS:
            raise ValueError(f"unknown `mi_bound` {self.mi_bound!r}; choose from {MI_BOUNDS}")
        if self.latent_input not in LATENT_INPUTS:
            raise ValueError(f"unknown `latent_input` {self.latent_input!r}; choose from "
                             f"{LATENT_INPUTS}")
        if self.latent not in LATENTS:
            raise ValueError(f"unknown `latent` {self.latent!r}; choose from {LATENTS}")
        if self.latent == "categorical" and self.num_latents < 2:
            raise ValueError(f"a categorical latent needs `num_latents` >= 2, got "
                             f"{self.num_latents!r}")
        if self.action_input not in ACTION_INPUTS:
            raise ValueError(f"unknown `action_input` {self.action_input!r}; choose from "
                             f"{ACTION_INPUTS}")
        if self.action_input == "late" and len(self.hidden) < 2:
            raise ValueError(f"`action_input='late'` needs at least two hidden layers, got "
                             f"`hidden` = {self.hidden}")
        if (self.action_input == "late" and self.q_hidden is not None
                and len(self.q_hidden) < 2):
            raise ValueError(f"`action_input='late'` needs at least two hidden layers, got "
                             f"`q_hidden` = {self.q_hidden}")
        if self.learner not in LEARNERS:
            raise ValueError(f"unknown `learner` {self.learner!r}; choose from {LEARNERS}")
        _positive("gumbel_temperature", self.gumbel_temperature)
        for name in ("exploration_noise", "policy_reg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)
                                           and v >= 0):
                raise ValueError(f"`{name}` must be finite and >= 0, got {v!r}")
        if self.learner == "maddpg" and (self.use_mi or self.z_size or self.learn_alpha):
            raise ValueError("MADDPG (`learner='maddpg'`) has no latent, no MI bound and no "
                             "learned temperature: build it with maddpg_config")
        if self.mi_cross_grad not in MI_CROSS_GRADS:
            raise ValueError(f"unknown `mi_cross_grad` {self.mi_cross_grad!r}; choose from "
                             f"{MI_CROSS_GRADS}")
        for name in ("share_actors", "normalize_reward"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"`{name}` must be True or False, got "
                                 f"{getattr(self, name)!r}")
        if self.target_entropy_ratio is not None and (
                isinstance(self.target_entropy_ratio, bool)
                or not isinstance(self.target_entropy_ratio, int | float)
                or not 0.0 <= self.target_entropy_ratio <= 1.0):
            raise ValueError(f"`target_entropy_ratio` must be None or in [0, 1], got "
                             f"{self.target_entropy_ratio!r}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"`batch_size` ({self.batch_size}) must not exceed `buffer_size` "
                             f"({self.buffer_size})")

    @property
    def q_widths(self) -> tuple[int, ...]:
        """The variational ``q`` networks' hidden widths: ``q_hidden`` or ``hidden``."""
        return self.hidden if self.q_hidden is None else self.q_hidden

    @property
    def use_mi(self) -> bool:
        """Whether the MI bound is on (``beta_mi > 0``, ``beta_mi_end > 0`` or an MI
        warm-up)."""
        return (self.beta_mi > 0 or (self.beta_mi_end or 0.0) > 0
                or self.mi_warmup_updates > 0)

    @property
    def z_size(self) -> int:
        """Length of the latent input: ``latent_dim`` (Gaussian), ``num_latents`` (one-hot)."""
        return self.num_latents if self.latent == "categorical" else self.latent_dim

    @property
    def steps_per_chunk_total(self) -> int:
        """Transitions per chunk: ``steps_per_chunk * num_envs``."""
        return self.steps_per_chunk * self.num_envs

    @property
    def num_chunks(self) -> int:
        """Chunks of the run: ``ceil(total_steps / (steps_per_chunk * num_envs))``."""
        return -(-self.total_steps // self.steps_per_chunk_total)

    @property
    def start_iterations(self) -> int:
        """Iterations of uniform random actions before learning:
        ``ceil(learning_starts / num_envs)``."""
        return -(-self.learning_starts // self.num_envs)

    @property
    def learning_updates(self) -> int:
        """Gradient updates of the run after ``learning_starts`` (the warm-up's budget)."""
        iters = self.num_chunks * self.steps_per_chunk - self.start_iterations
        return max(iters, 0) * self.updates_per_step

    @property
    def algorithm(self) -> str:
        """``"maddpg"`` (``learner="maddpg"``), ``"masac"`` without MI and latent, else
        ``"vm3ac"``."""
        if self.learner == "maddpg":
            return "maddpg"
        return "masac" if not self.use_mi and self.z_size == 0 else "vm3ac"

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        if self.q_hidden is not None:
            d["q_hidden"] = list(self.q_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> VM3ACConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise ``ValueError``)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown VM3ACConfig fields {unknown}")
        d = dict(d)
        for name in ("hidden", "q_hidden"):
            if d.get(name) is not None:
                d[name] = tuple(d[name])
        return cls(**d)


def masac_config(**kwargs) -> VM3ACConfig:
    """The MASAC baseline: a :class:`VM3ACConfig` with ``beta_mi = 0`` and no latent.

    Everything else (temperature, target entropy, critic, replay) is shared with VM3-AC.
    """
    for name in ("beta_mi", "latent_dim", "beta_mi_end", "mi_warmup_updates"):
        if kwargs.get(name) not in (None, 0):
            raise ValueError(f"MASAC has `{name}` = 0, got {kwargs[name]!r}")
    if kwargs.get("latent", "gaussian") != "gaussian":
        raise ValueError(f"MASAC has no latent, got `latent` = {kwargs['latent']!r}")
    if kwargs.get("learner", "soft") != "soft":
        raise ValueError(f"MASAC is a soft learner, got `learner` = {kwargs['learner']!r}")
    return VM3ACConfig(**{**kwargs, "beta_mi": 0.0, "beta_mi_end": None, "latent_dim": 0,
                          "latent": "gaussian"})


# Training setups that learn, per env family. Shared by both algorithms; the VM3-AC extras
# apply to VM3-AC only.
PRESETS: dict[str, dict] = {
    # One-step games (gamma = 0): a buffer as long as the run (the uniform warm-up data is
    # never evicted), ~3 000 updates, the critic 2x faster than the actor, small alpha.
    "matrix": dict(total_steps=6_400, num_envs=8, steps_per_chunk=100, updates_per_step=4,
                   actor_every=2, buffer_size=6_400, batch_size=128, learning_starts=400,
                   gamma=0.0, tau=0.05, actor_lr=1e-3, critic_lr=3e-3, q_lr=3e-3,
                   alpha_lr=1e-3, alpha=0.1, learn_alpha=False, hidden=(32,),
                   reward_scale=0.1),
    # 25-step MPE episodes: gamma 0.95, bootstrap through the time limit, batch 256.
    "mpe": dict(total_steps=1_000_000, num_envs=16, steps_per_chunk=125, updates_per_step=2,
                buffer_size=1_000_000, batch_size=256, learning_starts=10_000, gamma=0.95,
                tau=0.005, actor_lr=3e-4, critic_lr=1e-3, q_lr=1e-3, alpha=0.05,
                learn_alpha=True, hidden=(64, 64), bootstrap="truncation"),
    # SMAX: discrete, action masks, episodes end by a win, a loss or the step limit (100
    # steps, no truncation flag: every end is a termination). One actor shared by the agents
    # (their index appended), the actions entering the critics after one state layer,
    # 3-step returns from replayed sequences, rewards over the running return's scale,
    # entropy targets from each state's legal actions; 64 envs and one update per
    # iteration (MASAC >= 5 000 env steps/s on 3m on a shared 2-core CPU). Tuned on 3m
    # (docs/benchmarks.md); 2 x 10^5 env steps.
    "smax": dict(total_steps=200_000, num_envs=64, steps_per_chunk=25, updates_per_step=1,
                 buffer_size=200_000, batch_size=256, learning_starts=5_000, gamma=0.99,
                 tau=0.005, actor_lr=3e-4, critic_lr=1e-3, q_lr=1e-3, alpha=0.05,
                 learn_alpha=True, hidden=(64, 64), bootstrap="auto", share_actors=True,
                 action_input="late", n_step=3, normalize_reward=True,
                 target_entropy_ratio=0.3),
}
VM3AC_EXTRAS: dict[str, dict] = {
    # A reward-free MI warm-up (1000 of the 3000 updates, temperature 0.01): the latent
    # values take different coordinated joint actions; then reward learning with a small
    # beta that keeps them apart, and the critic picks z* among the modes (16 seeds,
    # climbing: 8/16 optimal at z*, 5/16 on a second set of 16 seeds; MASAC and no warm-up
    # 0/16 on both; penalty k = -10: 16/16).
    "matrix": dict(beta_mi=0.1, mi_warmup_updates=1000, mi_warmup_alpha=0.01,
                   latent="categorical", num_latents=8),
    # The bilinear actor: a mixture latent costs one small product, not an actor pass (about
    # half the update time of "concat": the benchmarks page; the 10^6-step run used it).
    "mpe": dict(beta_mi=0.05, latent="gaussian", latent_dim=4, mixture_size=8,
                latent_input="bilinear"),
    # Four latent values, the bilinear actor (the mixture's logits from one trunk pass), a
    # narrow q, and the score-function estimate of the other agents' q terms: the update
    # alone about 1.5x MASAC's time on 2s3z and 3m (1.47x / 1.36x its FLOPs; figures in
    # benchmarks/vm3ac.py).
    "smax": dict(beta_mi=0.05, latent="categorical", num_latents=4, latent_input="bilinear",
                 q_hidden=(32, 32), mi_cross_grad="score"),
}


def preset(family: str, algorithm: str = "vm3ac", **overrides) -> VM3ACConfig:
    """The training setup of an env family.

    Args:
        family: ``"matrix"`` (one-step games), ``"mpe"`` (JaxMARL / mpe2 particle envs) or
            ``"smax"`` (JaxMARL's StarCraft micromanagement).
        algorithm: ``"vm3ac"``, ``"masac"`` or ``"maddpg"``.
        overrides: fields to change (e.g. ``total_steps``).

    Raises:
        ValueError: unknown family or algorithm, or a bad field value.
    """
    if family not in PRESETS:
        raise ValueError(f"unknown preset family {family!r}; choose from {tuple(PRESETS)}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown `algorithm` {algorithm!r}; choose from {ALGORITHMS}")
    if algorithm == "masac":
        return masac_config(**{**PRESETS[family], **overrides})
    if algorithm == "maddpg":
        from infomarl.policies.maddpg import preset as maddpg_preset

        return maddpg_preset(family, **overrides)
    return VM3ACConfig(**{**PRESETS[family], **VM3AC_EXTRAS[family], **overrides})
