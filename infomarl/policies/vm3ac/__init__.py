r"""VM3-AC: variational maximum mutual information multi-agent actor-critic (and MASAC).

Centralized training, decentralized execution, for ``N`` agents with observations ``o^i``,
actions ``a^i`` and a global state ``s`` (the env's ``obs["world_state"]`` where it provides
one, the JaxMARL convention; otherwise the concatenated observations).

- **Objective.** The team return, the entropy bonus (temperature ``alpha``, one temperature
  shared with MASAC), plus ``beta_mi`` times a lower bound on the mutual information between
  the agents' simultaneous actions. A shared latent ``z`` (Gaussian ``N(0, I)`` or categorical
  over ``num_latents`` values) enters every actor ``pi^i(a^i | o^i, z)``; that shared input is
  what makes the actions' MI non-zero. The bound (:mod:`~infomarl.policies.vm3ac.losses`) is
  ``sum_j H_j + E log q^j(a^j | a^{-j}, s)`` with a one-vs-rest variational ``q^j``, and
  ``H_j`` the marginal entropy ``H(a^j | s)`` (``mi_bound="marginal"``, default, a valid lower
  bound) or the published conditional ``H(a^j | s, z)`` (``"paper"``, never positive).
- **Critic.** Twin centralized soft ``Q_k(s, a)`` with Polyak targets
  (``optax.incremental_update``); target
  ``y = r + gamma (1 - d) [min_k Q'_k(s', a') - alpha sum_j log pi^j + beta B(s', a', z')]``
  with a fresh ``z'``; ``d`` marks a termination (time limits bootstrap).
- **Actor.** Maximize ``min_k Q_k(s, a) - alpha sum_j log pi^j + beta B`` with all agents'
  actions sampled jointly under one ``z``: reparameterized tanh-Gaussians, or for discrete
  actions the exact expectation over each agent's own action. Action masks (SMAX) are
  honoured everywhere.
- **MI warm-up** (``mi_warmup_updates``, not in the paper; the matrix preset's default): the
  first updates ascend the MI bound without the reward, so that the latent values map to
  different coordinated joint actions; reward learning follows and the critic chooses ``z*``
  among them. ``mi_warmup_updates = 0`` with ``mi_bound="paper"`` is the published method.
- **Execution** (:func:`act`): each agent needs only its own observation and ``z``: ``z = 0``,
  the shared-seed sequence ``z_t`` (:func:`shared_latent`, no communication), or ``z*``, the
  latent the centralized critic rates best, chosen at the end of training and stored with the
  policy (``act(..., z="best")``).
- **MASAC** is the same code with ``beta_mi = 0`` and no latent (:func:`masac_config`).

Layout: :mod:`.config` (:class:`VM3ACConfig`, :func:`preset`), :mod:`.losses` (pure
functions), :mod:`.policy` (actors, latents, :func:`act`), :mod:`.train` (:func:`make_trainer`,
:func:`make_train`), :mod:`.evaluate`. Checkpoints live in :mod:`infomarl.checkpoint`, env
descriptions in :mod:`infomarl.envs.spec`. The replay buffer (flashbax) is imported only when
a trainer is built: ``pip install "infomarl[rl]"``.
"""

from infomarl.checkpoint import CheckpointError, load_checkpoint, read_header, save_checkpoint
from infomarl.envs.spec import EnvSpec, env_spec
from infomarl.policies.vm3ac.config import (
    BOOTSTRAP_MODES,
    LATENT_INPUTS,
    LATENTS,
    MI_BOUNDS,
    PRESETS,
    VM3ACConfig,
    masac_config,
    preset,
)
from infomarl.policies.vm3ac.evaluate import EVAL_MODES, EvalResult, evaluate, evaluate_episodes
from infomarl.policies.vm3ac.losses import (
    actor_loss_continuous,
    actor_loss_discrete,
    critic_loss,
    discrete_action_mi,
    discrete_latent_mi,
    log_q,
    mi_bound_terms,
    policy_entropies,
    soft_target,
    temperature_loss,
    variational_loss,
)
from infomarl.policies.vm3ac.policy import (
    Policy,
    Sample,
    act,
    draw_latent,
    mixture_latents,
    sample_actions,
    sample_from_noise,
    shared_latent,
)
from infomarl.policies.vm3ac.train import (
    LOSS_NAMES,
    MI_NAMES,
    OptStates,
    Params,
    Trainer,
    TrainState,
    choose_latent,
    init_params,
    make_train,
    make_trainer,
)

__all__ = [
    "VM3ACConfig", "masac_config", "preset", "PRESETS", "MI_BOUNDS", "LATENTS", "LATENT_INPUTS",
    "BOOTSTRAP_MODES", "EnvSpec", "env_spec", "Policy", "Params", "OptStates", "TrainState",
    "Trainer", "Sample", "init_params", "make_trainer", "make_train", "choose_latent", "act",
    "shared_latent", "draw_latent", "mixture_latents", "sample_actions", "sample_from_noise",
    "log_q", "policy_entropies", "mi_bound_terms", "soft_target", "critic_loss",
    "actor_loss_continuous", "actor_loss_discrete", "variational_loss", "temperature_loss",
    "discrete_action_mi", "discrete_latent_mi", "evaluate", "evaluate_episodes", "EvalResult",
    "EVAL_MODES", "save_checkpoint", "load_checkpoint", "read_header", "CheckpointError",
    "LOSS_NAMES", "MI_NAMES",
]
