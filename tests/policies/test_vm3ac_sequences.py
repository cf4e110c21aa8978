"""The SMAX preset's replay options: frame histories, n-step targets from replayed sequences,
the running return scale, the legal-action entropy target, shared actors, and the options'
bad input. A deterministic toy env (rewards and observations known in advance) makes every
replayed target checkable by hand; no SMAX compile in the quick set."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MatrixGame
from infomarl.envs.base import Box, Discrete, MultiAgentEnv
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac.policy import stack_frames
from infomarl.policies.vm3ac.train import RewardStats, sequence_batch

EPISODE = 3  # the toy env's episode length


class Countdown(MultiAgentEnv):
    """Two agents, episodes of ``EPISODE`` steps whatever they do: the observation at step
    ``t`` is ``[t + 1, 10 * agent]``, the team reward of step ``t`` is ``t + 1``, and the
    episode terminates after step ``EPISODE - 1`` (no truncation)."""

    @property
    def agents(self):
        return ("a0", "a1")

    def observation_space(self, agent):
        return Box(-100.0, 100.0, (2,))

    def action_space(self, agent):
        return Discrete(2)

    def _obs(self, t):
        return {a: jnp.array([t + 1.0, 10.0 * i]) for i, a in enumerate(self.agents)}

    def reset(self, key):
        return self._obs(0), jnp.zeros((), jnp.int32)

    def step_env(self, key, state, actions):
        reward = (state + 1).astype(jnp.float32)
        t = state + 1
        done = t >= EPISODE
        rewards = {a: reward for a in self.agents}
        dones = {a: done for a in self.agents} | {"__all__": done}
        return self._obs(t), t, rewards, dones, {}


TINY = dict(num_envs=2, steps_per_chunk=6, batch_size=8, buffer_size=48, learning_starts=6,
            hidden=(8, 8), gamma=0.9, total_steps=24, bootstrap="termination")


def _reference(seq, history, n_step, gamma):
    """``sequence_batch`` step by step (float64): walk back over the history and forward over
    the n steps, stopping at the first episode end."""
    done = np.asarray(seq["done"]) > 0.5
    obs, nxt = np.asarray(seq["obs"], float), np.asarray(seq["next_obs"], float)
    rew, term = np.asarray(seq["reward"], float), np.asarray(seq["terminated"], float)
    t0 = history - 1
    out = {"obs": [], "next_obs": [], "reward": [], "discount": []}
    for b in range(done.shape[0]):
        def frames(t, b=b):
            return [obs[b, i] if i >= 0 and not done[b, i:t].any() else np.zeros_like(obs[b, 0])
                    for i in range(t - history + 1, t + 1)]

        cur = frames(t0)
        total, e = 0.0, n_step - 1
        for k in range(n_step):
            total += gamma ** k * rew[b, t0 + k]
            if done[b, t0 + k]:
                e = k
                break
        later = frames(t0 + e)[1:] + [nxt[b, t0 + e]]
        out["obs"].append(np.concatenate(cur, axis=-1))
        out["next_obs"].append(np.concatenate(later, axis=-1))
        out["reward"].append(total)
        out["discount"].append(gamma ** (e + 1) * (1.0 - term[b, t0 + e]))
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("history,n_step", [(1, 3), (3, 1), (2, 3)])
def test_sequence_batch_matches_a_step_by_step_reference(history, n_step):
    """Random sequences with episode ends anywhere (termination or truncation): frames,
    n-step rewards, discounts and bootstrap inputs as walked out by hand."""
    rng = np.random.default_rng(history * 10 + n_step)
    b, length, n, o = 64, history - 1 + n_step, 2, 3
    done = rng.random((b, length)) < 0.3
    seq = {"obs": rng.normal(size=(b, length, n, o)),
           "next_obs": rng.normal(size=(b, length, n, o)),
           "reward": rng.normal(size=(b, length)), "done": done.astype(float),
           "terminated": (done & (rng.random((b, length)) < 0.5)).astype(float),
           "action": rng.integers(0, 4, (b, length, n)).astype(np.int32),
           "mask": rng.random((b, length, n, 4)) < 0.8,
           "next_mask": rng.random((b, length, n, 4)) < 0.8}
    seq = {k: jnp.asarray(v, jnp.float32 if v.dtype == float else v.dtype) for k, v in seq.items()}
    got = sequence_batch(seq, history=history, n_step=n_step, gamma=0.9, world_state=False)
    want = _reference(seq, history, n_step, 0.9)
    for k in ("obs", "next_obs", "reward", "discount"):
        # float32 sums of at most n_step O(1) terms: 1e-5
        np.testing.assert_allclose(np.asarray(got[k]), want[k], rtol=1e-5, atol=1e-5, err_msg=k)
    np.testing.assert_array_equal(got["action"], seq["action"][:, history - 1])
    assert got["state"].shape == (b, n * o) and got["mask"].shape == (b, n, 4)


def test_stack_frames_shifts_and_restarts():
    h = jnp.arange(12.0).reshape(1, 3, 4)[:, :, :2].reshape(1, 3, 2)  # [E=1, H=3, O=2]
    new = jnp.array([[9.0, 9.0]])
    np.testing.assert_array_equal(stack_frames(h, new, False)[0], [h[0, 1], h[0, 2], [9, 9]])
    np.testing.assert_array_equal(stack_frames(h, new, jnp.array([True]))[0],
                                  [[0, 0], [0, 0], [9, 9]])


def test_reward_stats_track_the_discounted_return():
    """Welford over every step's discounted return equals NumPy's variance of the same
    values; the return restarts after an episode end."""
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(50, 3))
    dones = rng.random((50, 3)) < 0.2
    stats = RewardStats.init(3)
    ret, seen = np.zeros(3), []
    for r, d in zip(rewards, dones, strict=True):
        stats = stats.update(jnp.asarray(r, jnp.float32), jnp.asarray(d), 0.9)
        ret = 0.9 * ret + r
        seen.extend(ret)
        ret = np.where(d, 0.0, ret)
    np.testing.assert_allclose(stats.ret, ret, rtol=1e-5)
    np.testing.assert_allclose(float(stats.scale()), np.std(seen, ddof=1), rtol=1e-4)
    assert float(RewardStats.init(2).scale()) == 1.0


@pytest.mark.slow
def test_replayed_targets_of_a_run_are_the_envs_n_step_returns():
    """A run on the toy env with a 2-frame history and 2-step returns: every replayed
    transition's reward, discount and frames are those the env's fixed dynamics give for
    the step the frame shows (the replay keeps each env's steps in order across resets)."""
    import flashbax as fbx

    gamma, history, n_step = 0.9, 2, 2
    cfg = vm3ac.masac_config(**TINY, obs_history=history, n_step=n_step, share_actors=True)
    env = Countdown()
    trainer = vm3ac.make_trainer(cfg, env)
    state = jax.jit(trainer.init)(jax.random.key(0))
    for _ in range(trainer.num_chunks):
        state, metrics = jax.jit(trainer.chunk)(state)
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    assert state.frames.shape == (2, 2, history, 2)
    buf = fbx.make_trajectory_buffer(add_batch_size=2, sample_batch_size=64,
                                     sample_sequence_length=history - 1 + n_step, period=1,
                                     min_length_time_axis=3, max_length_time_axis=24)
    seq = buf.sample(state.buffer, jax.random.key(1)).experience
    batch = sequence_batch(seq, history=history, n_step=n_step, gamma=gamma, world_state=False)
    obs = np.asarray(batch["obs"])  # [B, N, history * 2]: (t_prev + 1, id, t + 1, id)
    t = obs[:, 0, 2] - 1
    prev = np.where(t > 0, t, 0.0)  # the earlier frame shows t (step t - 1); zeros at a start
    np.testing.assert_array_equal(obs[:, 0, 0], prev)
    np.testing.assert_array_equal(obs[:, 1, 1], np.where(t > 0, 10.0, 0.0))
    last = t == EPISODE - 1
    want_r = np.where(last, t + 1, (t + 1) + gamma * (t + 2))
    want_d = np.where(last | (t + 1 == EPISODE - 1), 0.0, gamma ** 2)
    np.testing.assert_allclose(batch["reward"], want_r, rtol=1e-6)
    np.testing.assert_allclose(batch["discount"], want_d, rtol=1e-6)
    policy = state.params.policy
    assert policy.shared and policy.history == history and policy.obs_dim == 4
    res = vm3ac.evaluate_episodes(jax.random.key(2), policy, env, 3, max_steps=10)
    np.testing.assert_array_equal(res.length, [EPISODE] * 3)
    np.testing.assert_allclose(res.returns, [6.0] * 3)


def test_legal_action_entropy_target():
    """``target_entropy_ratio`` sets each state's target from its legal actions."""
    from infomarl.envs.spec import EnvSpec
    from infomarl.policies.vm3ac.train import Optimizers, _Updater

    spec = EnvSpec(("a", "b"), 1, 2, False, True, 4, action_masks=True)
    cfg = vm3ac.VM3ACConfig(target_entropy_ratio=0.5, total_steps=2000)
    up = _Updater(cfg, spec, Optimizers.build(cfg))
    mask = jnp.array([[[1, 1, 1, 1], [1, 0, 0, 0]]], bool)
    np.testing.assert_allclose(up.entropy_target(mask), [[0.5 * math.log(4), 0.0]], rtol=1e-6)
    fixed = _Updater(dataclasses.replace(cfg, target_entropy_ratio=None), spec,
                     Optimizers.build(cfg))
    assert fixed.entropy_target(mask) == pytest.approx(0.2 * math.log(4))


@pytest.mark.parametrize("kwargs,match", [
    ({"target_entropy_ratio": 1.5}, "target_entropy_ratio"),
    ({"obs_history": 0}, "obs_history"),
    ({"n_step": 0}, "n_step"),
    ({"share_actors": 1}, "share_actors"),
    ({"action_input": "middle"}, "action_input"),
    ({"action_input": "late", "hidden": (8,)}, "two hidden layers"),
    ({"mi_cross_grad": "reinforce"}, "mi_cross_grad"),
    ({"learning_starts": 5000, "total_steps": 4000}, "first gradient update"),
])
def test_option_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        vm3ac.VM3ACConfig(**kwargs)


def test_sequence_options_need_episodes_of_several_steps():
    cfg = vm3ac.masac_config(**{**TINY, "bootstrap": "auto"}, obs_history=2)
    with pytest.raises(ValueError, match="MatrixGame"):
        vm3ac.make_trainer(cfg, MatrixGame("climbing"))
    with pytest.raises(ValueError, match="buffer_size"):
        vm3ac.make_trainer(dataclasses.replace(cfg, n_step=30), Countdown())
