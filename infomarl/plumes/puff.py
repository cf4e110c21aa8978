"""Intermittent, meandering puff plume (after Farrell, Murlis, Long, Li & Cardé 2002).

A source releases puffs at a fixed rate. Every puff is advected by one spatially uniform wind
whose direction turns slowly (an Ornstein-Uhlenbeck process around the mean direction), its
centre also takes an independent random walk (small-scale turbulence), and it grows as it
ages: a Gaussian puff of standard deviation ``sqrt(initial_sd^2 + growth * age)`` in all three
axes, held at the release height and reflected at the ground. Puffs live in a fixed-capacity
ring buffer (static shapes), so the oldest, farthest downwind, drop out.

Instantaneous concentrations are intermittent (mostly near zero off the meandering puff train,
occasionally far above the mean); averaged over a long time they approach a Gaussian plume of
the same mean wind, :meth:`PuffPlume.mean`. The plume is a world to test a filter against, not
a model a filter can invert: the particle filter believes a :class:`GaussianPlume`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from infomarl._validation import (
    as_float_array,
    check_finite,
    check_positive,
    check_positive_int,
    check_shape_last,
    is_concrete,
)
from infomarl.plumes.base import AbstractPlume
from infomarl.plumes.gaussian import taylor_meander_variance
from infomarl.plumes.source import SourceParams
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["PuffPlume", "PuffState"]


class PuffState(NamedTuple):
    """The puff world at one instant. ``P = PuffPlume.max_puffs``.

    Attributes:
        xy: puff centres ``[P, 2]`` (m).
        age: time since each puff's release ``[P]`` (s).
        mass: mass each puff carries ``[P]`` (g); ``0`` in slots not yet written.
        head: the ring-buffer slot the next puff is written to (int32 scalar).
        meander: the wind direction's current offset from the mean direction (rad, scalar).
        steps: ``dt`` steps taken since :meth:`PuffPlume.init` (int32 scalar).
        source: the release (scalar fields): position (m) and ``log_rate`` (log g/s).
    """

    xy: Array
    age: Array
    mass: Array
    head: Array
    meander: Array
    steps: Array
    source: SourceParams


def _check(name: str, value, *, allow_zero: bool) -> None:
    if is_concrete(value):
        check_positive(name, value, allow_zero=allow_zero)


class PuffPlume(AbstractPlume):
    """A source of Gaussian puffs in a meandering wind: instantaneous, intermittent readings.

    Dynamics, one step of ``dt`` seconds: every puff moves by ``wind_speed * dt`` along the
    current wind direction ``wind_direction + meander`` plus an independent Gaussian
    displacement of sd ``turbulence_sd * sqrt(dt)`` per axis; ages grow by ``dt``; the source
    releases the puffs due in the step (one every ``1 / release_rate`` s, each carrying
    ``exp(log_rate) / release_rate`` g, placed where the wind has carried it since its release
    instant); then the meander takes its exact Ornstein-Uhlenbeck step,
    ``meander <- a * meander + meander_sd * sqrt(1 - a^2) * N(0, 1)``, ``a = exp(-dt /
    meander_time)``: stationary sd ``meander_sd``, correlation ``exp(-lag / meander_time)``.

    A puff of mass ``m`` and age ``t`` centred at ``(X, Y)`` and height ``H = release_height``
    contributes, at ``(x, y)`` and height ``z``,

    ``m / ((2 pi)^(3/2) s^3) exp(-((x - X)^2 + (y - Y)^2) / (2 s^2))
    [exp(-(z - H)^2 / (2 s^2)) + exp(-(z + H)^2 / (2 s^2))]``,  ``s^2 = initial_sd^2 +
    growth * t``:

    a Gaussian reflected at the ground, so its integral over the half-space ``z >= 0`` is
    ``m``. The ring buffer holds ``max_puffs`` puffs: a puff is overwritten
    ``max_puffs / release_rate`` s after its release, so the plume reaches about
    :attr:`reach` m downwind.

    Args:
        wind_speed: mean wind speed ``u`` (m/s, > 0).
        wind_direction: mean direction the wind blows **towards** (rad, counter-clockwise
            from +x), as :class:`GaussianPlume`.
        release_rate: puffs released per second (1/s, > 0). Static.
        meander_sd: stationary sd of the wind direction about its mean (rad, >= 0).
        meander_time: correlation time of the wind direction (s, > 0).
        turbulence_sd: random-walk spread of each puff's centre (m / sqrt(s), >= 0): after an
            age ``t`` a puff is ``turbulence_sd * sqrt(t)`` m (sd per axis) off the path of
            the wind, whatever ``dt``.
        growth: rate at which a puff's variance grows (m^2/s, >= 0).
        initial_sd: a puff's sd at release (m, > 0).
        release_height: height of the release and of every puff's centre (m, >= 0).
        sensor_height: height at which :meth:`concentration` reads (m, >= 0).
        max_puffs: capacity ``P`` of the ring buffer (>= puffs released per step). Static.
        dt: time step (s, > 0). Static.

    Example:
        >>> import jax, jax.numpy as jnp
        >>> plume = PuffPlume(max_puffs=256)
        >>> src = SourceParams(x=0.0, y=0.0, log_rate=0.0)
        >>> xy = jnp.array([[[20.0, 0.0], [-20.0, 0.0]]] * 3)  # [T=3, K=2, 2]
        >>> c = plume.simulate(jax.random.key(0), src, xy, spin_up_s=20.0)
        >>> c.shape, bool(jnp.all(c[:, 1] == 0.0))
        ((3, 2), True)
    """

    wind_speed: float | Array = 3.0
    wind_direction: float | Array = 0.0
    release_rate: float = eqx.field(default=10.0, static=True)
    meander_sd: float | Array = 0.15
    meander_time: float | Array = 30.0
    turbulence_sd: float | Array = 0.2
    growth: float | Array = 0.1
    initial_sd: float | Array = 0.1
    release_height: float | Array = 2.0
    sensor_height: float | Array = 1.5
    max_puffs: int = eqx.field(default=512, static=True)
    dt: float = eqx.field(default=0.1, static=True)

    def __check_init__(self):
        _check("wind_speed", self.wind_speed, allow_zero=False)
        if is_concrete(self.wind_direction):
            check_finite("wind_direction", self.wind_direction)
        check_positive("release_rate", self.release_rate)
        _check("meander_sd", self.meander_sd, allow_zero=True)
        _check("meander_time", self.meander_time, allow_zero=False)
        _check("turbulence_sd", self.turbulence_sd, allow_zero=True)
        _check("growth", self.growth, allow_zero=True)
        _check("initial_sd", self.initial_sd, allow_zero=False)
        _check("release_height", self.release_height, allow_zero=True)
        _check("sensor_height", self.sensor_height, allow_zero=True)
        check_positive_int("max_puffs", self.max_puffs)
        check_positive("dt", self.dt)
        if self.max_puffs < self.puffs_per_step:
            raise ValueError(
                f"`max_puffs` ({self.max_puffs}) must hold the {self.puffs_per_step} puffs "
                f"released in one step of dt = {self.dt} s at release_rate = "
                f"{self.release_rate}/s")

    # -- static bookkeeping ------------------------------------------------------------------
    @property
    def puffs_per_step(self) -> int:
        """The most puffs one step releases, ``ceil(release_rate * dt)`` (static)."""
        return max(1, math.ceil(float(self.release_rate) * float(self.dt) - 1e-9))

    @property
    def lifetime(self) -> float:
        """Seconds a puff stays in the ring buffer, ``max_puffs / release_rate``."""
        return self.max_puffs / float(self.release_rate)

    @property
    def reach(self) -> Array:
        """How far downwind the plume extends before puffs drop out (m), ``u * lifetime``."""
        return jnp.asarray(self.wind_speed) * self.lifetime

    def puff_sd(self, age: ArrayLike) -> Array:
        """A puff's sd at ``age`` (s, any shape): ``sqrt(initial_sd^2 + growth * age)`` (m)."""
        return jnp.sqrt(self.initial_sd**2 + self.growth * jnp.maximum(jnp.asarray(age), 0.0))

    def steps_for(self, seconds: float, *, name: str = "seconds",
                  allow_zero: bool = False) -> int:
        """``seconds`` (a Python number, a multiple of ``dt``) as a whole number of ``dt``
        steps, for :meth:`advance`; ``name`` is the argument an error names.

        Raises:
            TypeError: a traced ``seconds`` (it sets a loop length).
            ValueError: ``seconds`` negative (or zero without ``allow_zero``), or not a
                multiple of ``dt``.
        """
        if isinstance(seconds, jax.core.Tracer):
            raise TypeError(f"`{name}` must be a Python number (it sets a loop length)")
        check_positive(name, seconds, allow_zero=allow_zero)
        n = round(float(seconds) / float(self.dt))
        if abs(n * float(self.dt) - float(seconds)) > 1e-6 * max(1.0, float(seconds)):
            raise ValueError(f"`{name}` ({seconds} s) must be a multiple of dt = {self.dt} s")
        return n

    def _direction(self, meander: Array) -> Array:
        """Unit vector ``[2]`` of the current wind direction."""
        theta = self.wind_direction + meander
        return jnp.stack([jnp.cos(theta), jnp.sin(theta)])

    # -- dynamics ----------------------------------------------------------------------------
    def init(self, key: PRNGKey, params: SourceParams) -> PuffState:
        """An empty puff world (no puff released yet) with the meander drawn from its
        stationary distribution ``N(0, meander_sd^2)``.

        Args:
            key: PRNG key.
            params: one source (scalar fields): ``x, y`` (m), ``log_rate`` (log g/s).

        Returns:
            A :class:`PuffState` at time 0.
        """
        source = SourceParams(*(jnp.asarray(as_float_array(n, v)) for n, v in
                                zip(("params.x", "params.y", "params.log_rate"), params,
                                    strict=True)))
        if is_concrete(source):
            for name, value in zip(("params.x", "params.y", "params.log_rate"), source,
                                   strict=True):
                if jnp.ndim(value) != 0:
                    raise ValueError(f"`{name}` must be a scalar (vmap over sources), got "
                                     f"shape {jnp.shape(value)}")
                check_finite(name, value)
        dtype = jnp.result_type(source.x, float)
        p = self.max_puffs
        meander = jnp.asarray(self.meander_sd, dtype) * jax.random.normal(key, (), dtype)
        return PuffState(
            xy=jnp.zeros((p, 2), dtype), age=jnp.zeros((p,), dtype),
            mass=jnp.zeros((p,), dtype), head=jnp.zeros((), jnp.int32), meander=meander,
            steps=jnp.zeros((), jnp.int32), source=source)

    def step(self, key: PRNGKey, state: PuffState) -> PuffState:
        """Advance the world by one step of ``dt`` s (see the class docstring).

        Args:
            key: PRNG key.
            state: the :class:`PuffState`.

        Returns:
            The state ``dt`` s later.
        """
        key_walk, key_new, key_meander = jax.random.split(key, 3)
        dtype = state.age.dtype
        dt = jnp.asarray(self.dt, dtype)
        u = jnp.asarray(self.wind_speed, dtype)
        walk = jnp.asarray(self.turbulence_sd, dtype)
        e = self._direction(state.meander).astype(dtype)
        # Advect and age every puff (empty slots too: they carry no mass).
        xy = (state.xy + u * dt * e
              + walk * jnp.sqrt(dt) * jax.random.normal(key_walk, state.xy.shape, dtype))
        age = state.age + dt
        # Release the puffs due in (t, t + dt]: release instants m / rate, m = 1, 2, ...
        rdt = float(self.release_rate) * float(self.dt)
        k = state.steps.astype(dtype)
        first = jnp.floor(k * rdt)
        count = (jnp.floor((k + 1.0) * rdt) - first).astype(jnp.int32)
        j = jnp.arange(self.puffs_per_step)
        release_time = (first + 1.0 + j.astype(dtype)) / self.release_rate
        new_age = jnp.clip((k + 1.0) * dt - release_time, 0.0, dt)
        origin = jnp.stack([state.source.x, state.source.y]).astype(dtype)
        new_xy = (origin + u * new_age[:, None] * e
                  + walk * jnp.sqrt(new_age)[:, None]
                  * jax.random.normal(key_new, (self.puffs_per_step, 2), dtype))
        mass = jnp.exp(jnp.asarray(state.source.log_rate, dtype)) / self.release_rate
        slot = (state.head + j) % self.max_puffs
        write = j < count
        xy = xy.at[slot].set(jnp.where(write[:, None], new_xy, xy[slot]))
        age = age.at[slot].set(jnp.where(write, new_age, age[slot]))
        masses = state.mass.at[slot].set(jnp.where(write, mass, state.mass[slot]))
        # Exact Ornstein-Uhlenbeck step of the wind direction's offset.
        a = jnp.exp(-dt / jnp.asarray(self.meander_time, dtype))
        meander = (a * state.meander + jnp.asarray(self.meander_sd, dtype)
                   * jnp.sqrt(1.0 - a * a) * jax.random.normal(key_meander, (), dtype))
        return PuffState(xy, age, masses, (state.head + count) % self.max_puffs, meander,
                         state.steps + 1, state.source)

    def advance(self, key: PRNGKey, state: PuffState, num_steps: int) -> PuffState:
        """``num_steps`` (static int >= 0) calls of :meth:`step` in one ``lax.fori_loop``,
        the ``i``-th with ``jax.random.fold_in(key, i)``."""
        if num_steps == 0:
            return state
        return jax.lax.fori_loop(
            0, num_steps, lambda i, s: self.step(jax.random.fold_in(key, i), s), state)

    # -- observation ---------------------------------------------------------------------------
    def concentration(self, state: PuffState, xy: ArrayLike,
                      height: ArrayLike | None = None) -> Array:
        """Instantaneous concentration at ``xy``: the sum over the puffs in ``state``.

        Args:
            state: the :class:`PuffState`.
            xy: positions ``[..., 2]`` (m).
            height: height of the readings (m, broadcast against ``xy.shape[:-1]``);
                default ``sensor_height``.

        Returns:
            Concentration (g/m^3), shape ``xy.shape[:-1]`` (broadcast with ``height``).
        """
        xy = as_float_array("xy", xy)
        check_shape_last("xy", xy, 2)
        z = jnp.asarray(self.sensor_height if height is None else height)
        dtype = state.age.dtype
        s2 = self.puff_sd(state.age) ** 2  # [P]
        h = jnp.asarray(self.release_height, dtype)
        r2 = jnp.sum((xy[..., None, :] - state.xy) ** 2, -1)  # [..., P]
        zz = z[..., None]
        vertical = (jnp.exp(-0.5 * (zz - h) ** 2 / s2) + jnp.exp(-0.5 * (zz + h) ** 2 / s2))
        norm = state.mass / ((2.0 * math.pi) ** 1.5 * s2 * jnp.sqrt(s2))
        return jnp.sum(norm * jnp.exp(-0.5 * r2 / s2) * vertical, -1)

    def simulate(self, key: PRNGKey, params: SourceParams, xy_t: ArrayLike,
                 spin_up_s: float = 60.0, interval_s: float = 1.0) -> Array:
        """Instantaneous readings of a release along a sequence of reading positions.

        The world starts empty (:meth:`init`), develops for ``spin_up_s`` seconds, then row
        ``t`` of ``xy_t`` is read at time ``spin_up_s + t * interval_s``. One ``lax.scan``.

        Args:
            key: PRNG key.
            params: one source (scalar fields); ``jax.vmap`` over sources.
            xy_t: reading positions ``[T, ..., 2]`` (m): row ``t`` is read at once (e.g. ``K``
                agents, ``[T, K, 2]``).
            spin_up_s: seconds before the first reading (Python number, a multiple of ``dt``,
                >= 0); take it longer than the puffs need to cross the region read.
            interval_s: seconds between rows (Python number, a multiple of ``dt``, > 0).

        Returns:
            Concentrations (g/m^3), shape ``xy_t.shape[:-1]``.
        """
        xy_t = as_float_array("xy_t", xy_t)
        check_shape_last("xy_t", xy_t, 2)
        if jnp.ndim(xy_t) < 2:
            raise ValueError(f"`xy_t` must have shape (T, ..., 2), got {jnp.shape(xy_t)}")
        if is_concrete(xy_t):
            check_finite("xy_t", xy_t)
        n_spin = self.steps_for(spin_up_s, name="spin_up_s", allow_zero=True)
        n_sub = self.steps_for(interval_s, name="interval_s")
        key_init, key_spin, key_run = jax.random.split(key, 3)
        state = self.advance(key_spin, self.init(key_init, params), n_spin)

        def body(state, inputs):
            key_t, xy = inputs
            reading = self.concentration(state, xy)
            return self.advance(key_t, state, n_sub), reading

        keys = jax.random.split(key_run, xy_t.shape[0])
        _, readings = jax.lax.scan(body, state, (keys, xy_t))
        return readings

    # -- the long-time average -----------------------------------------------------------------
    def meander_variance(self, age: ArrayLike) -> Array:
        """Variance (m^2) of a puff's crosswind offset due to the meander at ``age`` (s):
        ``u^2 var(int_0^t meander)`` = ``2 u^2 meander_sd^2 T^2 (t / T - 1 + exp(-t / T))``,
        ``T = meander_time`` (the small-angle limit: ``sin(meander) ~ meander``):
        :func:`~infomarl.plumes.gaussian.taylor_meander_variance` at the distance the wind
        carries the puff, ``u t``."""
        u = self.wind_speed
        return taylor_meander_variance(u * jnp.maximum(jnp.asarray(age), 0.0), u,
                                       self.meander_sd, self.meander_time)

    def mean_sigmas(self, downwind_distance: ArrayLike) -> tuple[Array, Array]:
        """Crosswind and vertical sd (m) of the long-time-average plume at a downwind
        distance (m, > 0): ``sigma_y^2 = s^2 + meander_variance(t) + turbulence_sd^2 t``,
        ``sigma_z = s = puff_sd(t)``, ``t = distance / wind_speed``."""
        t = jnp.maximum(jnp.asarray(downwind_distance), 0.0) / self.wind_speed
        s = self.puff_sd(t)
        sigma_y = jnp.sqrt(s * s + self.meander_variance(t) + self.turbulence_sd**2 * t)
        return sigma_y, s

    def mean(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Long-time-average concentration (g/m^3) at ``xy[..., 2]`` (m), the Gaussian plume
        the puffs average to: ``Q / (2 pi u sy sz) exp(-c^2 / (2 sy^2)) [exp(-(z - H)^2 /
        (2 sz^2)) + exp(-(z + H)^2 / (2 sz^2))]`` with ``(sy, sz) = mean_sigmas(d)``, for a
        downwind distance ``0 < d < reach`` and crosswind offset ``c``; 0 elsewhere.

        A slender-plume, small-angle approximation: it neglects the along-wind spread of the
        puffs (good where ``d`` is many puff sds), the ``cos(meander)`` slowing of the
        downwind drift (a relative ``meander_sd^2 / 2``) and the puffs the ring buffer has
        dropped near ``reach``.
        """
        xy = as_float_array("xy", xy)
        check_shape_last("xy", xy, 2)
        dx = xy[..., 0] - params.x
        dy = xy[..., 1] - params.y
        cos, sin = jnp.cos(self.wind_direction), jnp.sin(self.wind_direction)
        d, c = dx * cos + dy * sin, -dx * sin + dy * cos
        inside = (d > 0.0) & (d < self.reach)
        safe_d = jnp.where(inside, d, 1.0)
        sy, sz = self.mean_sigmas(safe_d)
        z, h = self.sensor_height, self.release_height
        vertical = jnp.exp(-0.5 * ((z - h) / sz) ** 2) + jnp.exp(-0.5 * ((z + h) / sz) ** 2)
        conc = (jnp.exp(jnp.asarray(params.log_rate) - 0.5 * (c / sy) ** 2) * vertical
                / (2.0 * math.pi * self.wind_speed * sy * sz))
        return jnp.where(inside, conc, 0.0)
