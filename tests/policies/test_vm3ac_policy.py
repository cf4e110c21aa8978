"""VM3-AC execution and configuration: act (agent order, latents, masks, bad input), the
shared seed, the config, presets, env descriptions; the learner imports without flashbax."""

import json
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import Box, Discrete, MatrixGame
from infomarl.envs.spec import EnvSpec, env_spec
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac import VM3ACConfig

AGENTS = ("agent_0", "agent_1", "agent_2")


@pytest.fixture(scope="module")
def params():
    """3 agents, 3 options, a categorical latent of 4 values, obs length 2."""
    spec = EnvSpec(AGENTS, 2, 6, False, True, 3)
    cfg = VM3ACConfig(hidden=(8,), latent="categorical", num_latents=4)
    return eqx.filter_jit(vm3ac.init_params)(jax.random.key(0), cfg, spec)


def test_act_stacks_a_dict_in_the_env_agent_order(params):
    """A dict is read by agent name, whatever its insertion order (it used to be stacked in
    the dict's order)."""
    obs = jax.random.normal(jax.random.key(1), (3, 2)) * 3
    ordered = vm3ac.act(None, params, obs, 2)
    shuffled = {"world_state": jnp.zeros(6), "agent_2": obs[2], "agent_0": obs[0],
                "agent_1": obs[1]}
    assert vm3ac.act(None, params, shuffled, 2).tolist() == ordered.tolist()
    key = jax.random.key(5)
    assert (vm3ac.act(key, params, shuffled, 2).tolist()
            == vm3ac.act(key, params, obs, 2).tolist())
    # The agents see different things, so their order changes the distributions.
    z = jax.nn.one_hot(2, 4)
    assert not np.allclose(params.policy.dist(obs, z), params.policy.dist(obs[::-1], z))
    with pytest.raises(ValueError, match="missing agents"):
        vm3ac.act(None, params, {"agent_0": obs[0], "agent_1": obs[1]})


def test_act_latents_and_masks(params):
    obs = jax.random.normal(jax.random.key(2), (3, 2))
    policy = params.policy
    a0 = vm3ac.act(None, policy, obs)
    assert a0.dtype == jnp.int32 and a0.shape == (3,)
    assert a0.tolist() == vm3ac.act(None, policy, obs, 0).tolist()  # z = 0: the first value
    assert a0.tolist() == vm3ac.act(None, policy, obs, jax.nn.one_hot(0, 4)).tolist()
    # Decentralized: agent 0's action does not change when the others see something else.
    other = obs.at[1:].set(jax.random.normal(jax.random.key(3), (2, 2)) * 5)
    assert int(vm3ac.act(None, policy, other)[0]) == int(a0[0])
    # A mask that leaves one action per agent forces it, sampled or greedy.
    mask = jnp.zeros((3, 3), bool).at[:, 1].set(True)
    assert vm3ac.act(None, policy, obs, mask=mask).tolist() == [1, 1, 1]
    assert vm3ac.act(jax.random.key(4), policy, obs, mask=mask).tolist() == [1, 1, 1]
    # z="best" needs a chosen z*; once set, it is the stored latent.
    with pytest.raises(ValueError, match="z\\*"):
        vm3ac.act(None, policy, obs, "best")
    chosen = eqx.tree_at(lambda p: (p.best_z, p.has_best), policy,
                         (jax.nn.one_hot(3, 4), jnp.ones(())))
    assert (vm3ac.act(None, chosen, obs, "best").tolist()
            == vm3ac.act(None, policy, obs, 3).tolist())
    with pytest.raises(ValueError, match="unknown `z`"):
        vm3ac.act(None, policy, obs, "greedy")


def test_act_continuous_maps_onto_the_env_bounds():
    spec = EnvSpec(("a", "b"), 2, 4, False, False, 2, 0.0, 1.0)  # Box(0, 1) actions
    p = eqx.filter_jit(vm3ac.init_params)(jax.random.key(0), VM3ACConfig(hidden=(8,),
                                                                          latent_dim=2), spec)
    a = vm3ac.act(None, p, jnp.ones((2, 2)))
    mean, _ = p.policy.dist(jnp.ones((2, 2)), jnp.zeros(2))
    assert np.allclose(a, (jnp.tanh(mean) + 1) / 2, atol=1e-6)
    sampled = vm3ac.act(jax.random.key(0), p, jnp.ones((2, 2)))
    assert bool(jnp.all((sampled >= 0) & (sampled <= 1))) and not np.allclose(sampled, a)


def test_act_rejects_bad_input(params):
    with pytest.raises(ValueError, match="obs"):
        vm3ac.act(None, params, jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="`z`"):
        vm3ac.act(None, params, jnp.ones((3, 2)), jnp.zeros(5))
    with pytest.raises(ValueError, match="mask"):
        vm3ac.act(None, params, jnp.ones((3, 2)), mask=jnp.ones((3, 4), bool))
    with pytest.raises(TypeError, match="params"):
        vm3ac.act(None, "weights", jnp.ones((3, 2)))
    with pytest.raises(TypeError, match="PRNG key"):
        vm3ac.act(7, params, jnp.ones((3, 2)))


def test_act_takes_the_key_first_and_the_old_order_for_one_release(params):
    """``act(key, params, obs, z)``; the earlier ``act(params, obs, z, key)`` (positional or
    ``key=``) gives the same actions with a DeprecationWarning, and a raw ``uint32[2]`` key
    counts as a key. Inside ``jit`` the new order needs no warning."""
    import warnings

    obs = jax.random.normal(jax.random.key(6), (3, 2))
    key = jax.random.key(7)
    sampled, greedy = vm3ac.act(key, params, obs, 2), vm3ac.act(None, params, obs, 2)
    old_calls = [((params, obs, 2, key), {}), ((params, obs, 2), {"key": key}),
                 ((params, obs), {"z": 2, "key": key})]
    for args, kwargs in old_calls:
        with pytest.warns(DeprecationWarning, match=r"act\(key, params, obs, z\)"):
            assert vm3ac.act(*args, **kwargs).tolist() == sampled.tolist()
    with pytest.warns(DeprecationWarning):
        assert vm3ac.act(params, obs, 2).tolist() == greedy.tolist()
    raw = jax.random.key_data(key)
    assert raw.dtype == jnp.uint32 and raw.shape == (2,)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        assert vm3ac.act(raw, params, obs, 2).tolist() == vm3ac.act(
            jax.random.wrap_key_data(raw), params, obs, 2).tolist()
        jitted = jax.jit(lambda k, o: vm3ac.act(k, params, o, 2))
        assert jitted(key, obs).tolist() == sampled.tolist()


def test_shared_seed_gives_every_agent_the_same_latent():
    seed = jax.random.key(42)
    for categorical in (False, True):
        per_agent = [[vm3ac.shared_latent(seed, t, 4, categorical=categorical)
                      for t in range(6)] for _ in range(3)]
        for t in range(6):
            assert np.array_equal(per_agent[0][t], per_agent[1][t])
            assert np.array_equal(per_agent[0][t], per_agent[2][t])
        assert len({tuple(np.asarray(z).tolist()) for z in per_agent[0]}) > 1  # a sequence
    assert set(np.asarray(vm3ac.shared_latent(seed, 0, 4, categorical=True)).tolist()) == {0, 1}


# ---------------------------------------------------------------- config, presets, envs
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"actor_lr": 0.0}, "actor_lr"), ({"critic_lr": -1e-3}, "critic_lr"),
    ({"q_lr": float("nan")}, "q_lr"), ({"alpha_lr": 0}, "alpha_lr"),
    ({"batch_size": 0}, "batch_size"), ({"buffer_size": -5}, "buffer_size"),
    ({"num_envs": 0}, "num_envs"), ({"total_steps": 0}, "total_steps"),
    ({"beta_mi": -0.1}, "beta_mi"), ({"latent_dim": -1}, "latent_dim"),
    ({"gamma": 1.5}, "gamma"), ({"tau": 0.0}, "tau"), ({"hidden": ()}, "hidden"),
    ({"hidden": (8, 16)}, "hidden"), ({"bootstrap": "sometimes"}, "bootstrap"),
    ({"q_hidden": ()}, "q_hidden"), ({"q_hidden": (0,)}, "q_hidden"),
    ({"q_hidden": 32}, "q_hidden"), ({"q_hidden": (32, 16)}, "q_hidden"),
    ({"batch_size": 128, "buffer_size": 64}, "buffer_size"),
    ({"mi_bound": "exact"}, "mi_bound"), ({"latent": "uniform"}, "latent"),
    ({"latent_input": "sum"}, "latent_input"),
    ({"latent": "categorical", "num_latents": 1}, "num_latents"),
    ({"reward_scale": 0.0}, "reward_scale"), ({"actor_every": 0}, "actor_every"),
    ({"q_steps": 0}, "q_steps"), ({"beta_mi_end": -1.0}, "beta_mi_end"),
    ({"mi_warmup_updates": -1}, "mi_warmup_updates"),
    ({"mi_warmup_updates": 2.5}, "mi_warmup_updates"),
    ({"mi_warmup_updates": True}, "mi_warmup_updates"),
    ({"mi_warmup_updates": 10, "latent_dim": 0}, "mi_warmup_updates"),  # no latent
    ({"mi_warmup_alpha": -0.1}, "mi_warmup_alpha"),
    ({"mi_warmup_alpha": float("inf")}, "mi_warmup_alpha"),
    ({"mi_warmup_updates": 1175}, "mi_warmup_updates")])  # = every update of the run
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VM3ACConfig(**kwargs)


def test_mi_warmup_budget():
    """The warm-up counts gradient updates after ``learning_starts``: the default run has
    (13 chunks x 100 iterations - 125 exploration iterations) x 1 update = 1175."""
    cfg = VM3ACConfig()
    assert (cfg.start_iterations, cfg.learning_updates) == (125, 1175)
    assert VM3ACConfig(mi_warmup_updates=1174).mi_warmup_updates == 1174
    # The warm-up turns the MI machinery on even where beta_mi is 0 after it.
    assert VM3ACConfig(beta_mi=0.0, mi_warmup_updates=10).use_mi
    assert not VM3ACConfig(beta_mi=0.0).use_mi
    with pytest.raises(ValueError, match="mi_warmup_updates"):
        vm3ac.masac_config(mi_warmup_updates=10)
    assert vm3ac.masac_config(mi_warmup_updates=0).mi_warmup_updates == 0


def test_masac_shares_everything_but_the_mi_and_the_latent():
    cfg = vm3ac.masac_config(batch_size=32)
    assert cfg.beta_mi == 0 and cfg.z_size == 0 and not cfg.use_mi
    assert cfg.algorithm == "masac" and VM3ACConfig().algorithm == "vm3ac"
    assert VM3ACConfig().mi_bound == "marginal"
    for name in ("beta_mi", "latent_dim"):
        with pytest.raises(ValueError, match=name):
            vm3ac.masac_config(**{name: 1})
    assert VM3ACConfig.from_dict(cfg.to_dict()) == cfg
    narrow = VM3ACConfig(q_hidden=[16, 16], hidden=(8,))  # q nets of their own width
    assert narrow.q_widths == (16, 16) and VM3ACConfig(hidden=(8,)).q_widths == (8,)
    assert VM3ACConfig.from_dict(json.loads(json.dumps(narrow.to_dict()))) == narrow
    spec = EnvSpec(("a", "b"), 2, 4, True, False, 3, 0.0, 1.0)
    qnets = vm3ac.init_params(jax.random.key(0), narrow, spec).qnets
    assert qnets.net.width_size == 16 and qnets.net.depth == 2
    for family in vm3ac.PRESETS:
        v, m = vm3ac.preset(family), vm3ac.preset(family, "masac")
        same = {k for k in vm3ac.PRESETS[family]}
        assert {k: getattr(v, k) for k in same} == {k: getattr(m, k) for k in same}
        assert v.alpha == m.alpha and v.target_entropy == m.target_entropy  # one temperature
        assert v.critic_lr >= v.actor_lr  # a critic at least as fast as the actor
    assert vm3ac.preset("matrix").buffer_size >= vm3ac.preset("matrix").total_steps
    assert vm3ac.preset("mpe").gamma == 0.95 and vm3ac.preset("mpe").bootstrap == "truncation"
    with pytest.raises(ValueError, match="family"):
        vm3ac.preset("atari")


class _NoStep:
    agents = ("a", "b")

    def reset(self, key):
        return {}, None


class _WeirdSpace:
    shape = (2,)


class _WeirdEnv(MatrixGame):
    def action_space(self, agent):
        return _WeirdSpace()


class _MixedEnv(MatrixGame):
    def action_space(self, agent):
        return Discrete(3) if agent == "agent_0" else Discrete(4)


class _UnboundedEnv(MatrixGame):
    def action_space(self, agent):
        return Box(-np.inf, np.inf, (1,))


def test_env_validation():
    with pytest.raises(TypeError, match="step_env"):
        env_spec(_NoStep())
    with pytest.raises(TypeError, match="unsupported action space"):
        env_spec(_WeirdEnv())
    with pytest.raises(ValueError, match="same action space"):
        env_spec(_MixedEnv())
    with pytest.raises(ValueError, match="finite bounds"):
        env_spec(_UnboundedEnv())
    with pytest.raises(TypeError, match="config"):
        vm3ac.make_trainer({"batch_size": 8}, MatrixGame())
    spec = env_spec(MatrixGame("same", num_options=5))
    assert (spec.num_agents, spec.obs_dim, spec.state_dim, spec.discrete, spec.action_dim,
            spec.action_masks) == (2, 1, 2, True, 5, False)
    assert EnvSpec.from_dict(spec.to_dict()) == spec


def test_learner_imports_without_flashbax_and_says_what_to_install():
    """flashbax hidden: importing the package works; building a trainer says `pip install
    "infomarl[rl]"` (a subprocess, so this process's imports are untouched)."""
    code = (
        "import sys\n"
        "sys.modules['flashbax'] = None  # makes `import flashbax` raise ImportError\n"
        "import infomarl, infomarl.policies\n"
        "from infomarl.policies import vm3ac\n"
        "from infomarl.envs import MatrixGame\n"
        "try:\n"
        "    vm3ac.make_trainer(vm3ac.VM3ACConfig(), MatrixGame())\n"
        "except ImportError as err:\n"
        "    print('ERR', err)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env={"JAX_PLATFORMS": "cpu", **__import__("os").environ})
    assert out.returncode == 0, out.stderr[-2000:]
    assert 'pip install "infomarl[rl]"' in out.stdout
