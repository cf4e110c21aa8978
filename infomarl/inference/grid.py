"""Exact Bayesian beliefs over the cells of a regular grid, and the grid hit model of OTTO."""

from __future__ import annotations

import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp, xlogy

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes.isotropic import _K0_LARGE, _K0_SMALL
from infomarl.plumes.sensors import PoissonSensor, ThresholdSensor
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["GridBelief", "HitModel", "otto_mean_hits", "POISSON_TAIL_EPS"]

#: Poisson truncation of the exact EIG sum for a ``Scenario`` (as for particle beliefs).
POISSON_TAIL_EPS = 1e-6
# OTTO's detector: agent step size over agent radius (``dx / a``).
_DX_OVER_A = 2.0
# Probability that the source lies outside the automatic grid, after any initial hit.
_P_SOURCE_OUT = 1e-3


def _float():
    return jnp.result_type(float)


# =============================================================================================
# OTTO's hit model (host side, float64)
# =============================================================================================
def _k0_np(x: np.ndarray) -> np.ndarray:
    """``K0(x)`` in float64 NumPy (Abramowitz & Stegun 9.8.5 / 9.8.6, ~2e-7 relative)."""
    x = np.asarray(x, np.float64)
    small = x <= 2.0
    xs = np.where(small, x, 1.0)
    xl = np.where(small, 2.0, x)
    t = (0.5 * xs) ** 2
    poly_s = np.polyval(_K0_SMALL[::-1], t)
    k_small = -np.log(0.5 * xs) * np.i0(xs) + poly_s
    poly_l = np.polyval(_K0_LARGE[::-1], 2.0 / xl)
    with np.errstate(under="ignore"):
        k_large = np.exp(-xl) / np.sqrt(xl) * poly_l
    return np.where(small, k_small, k_large)


def _check_otto_params(dims, lambda_over_dx, r_dt) -> tuple[int, float, float]:
    if isinstance(dims, bool) or not isinstance(dims, int | np.integer) or not 1 <= dims <= 3:
        raise ValueError(f"`dims` must be 1, 2 or 3, got {dims!r}")
    try:
        lam, rate = float(lambda_over_dx), float(r_dt)
    except (TypeError, ValueError) as err:
        raise TypeError("`lambda_over_dx` and `r_dt` must be numbers") from err
    if not (math.isfinite(lam) and lam >= 1.0):
        raise ValueError(f"`lambda_over_dx` must be finite and >= 1 (the plume's length scale "
                         f"in cells), got {lambda_over_dx!r}")
    if not (math.isfinite(rate) and rate > 0.0):
        raise ValueError(f"`r_dt` must be finite and > 0, got {r_dt!r}")
    return int(dims), lam, rate


def otto_mean_hits(dims: int, lambda_over_dx: float, r_dt: float, r: ArrayLike) -> np.ndarray:
    """Mean number of hits per step at cell distance ``r`` from the source (OTTO's model).

    ``mu(r) = mu0 * K0(r / lambda) / K0(1)`` in 2-D with ``mu0 = R_dt K0(1) / ln(2 lambda)``;
    ``mu0 * exp(1 - r / lambda)`` in 1-D with ``mu0 = R_dt e^-1 / (1 - 1 / (2 lambda))``;
    ``mu0 * (lambda / r) * exp(1 - r / lambda)`` in 3-D with ``mu0 = R_dt e^-1 / (2 lambda)``
    (``lambda = lambda_over_dx`` in cells; the detector radius is half a cell). ``r = 0`` is
    read as ``r = 1``.

    Args:
        dims: 1, 2 or 3.
        lambda_over_dx: plume length scale in cells (>= 1).
        r_dt: source emission rate times the time step (> 0).
        r: distances (cells, >= 0), any shape.

    Returns:
        ``mu(r)`` (hits per step), float64 NumPy, the shape of ``r``.

    Example:
        >>> round(float(otto_mean_hits(2, 1.0, 2.0, 1.0)), 4)
        1.2148
    """
    dims, lam, rate = _check_otto_params(dims, lambda_over_dx, r_dt)
    r = np.asarray(r, np.float64)
    r = np.where(r == 0, 1.0, r)
    a_over_lam = 1.0 / (lam * _DX_OVER_A)
    with np.errstate(under="ignore"):
        if dims == 1:
            return rate * math.exp(-1.0) / (1.0 - a_over_lam) * np.exp(1.0 - r / lam)
        if dims == 2:
            return rate / math.log(lam * _DX_OVER_A) * _k0_np(r / lam)
        return rate * a_over_lam * math.exp(-1.0) * (lam / r) * np.exp(1.0 - r / lam)


def _lumped_poisson(mu: np.ndarray, num_hits: int) -> np.ndarray:
    """``P(h | mu)`` for ``h = 0 .. H-1``, the last value meaning ``>= H-1``: ``[H, *mu]``."""
    mu = np.asarray(mu, np.float64)
    with np.errstate(divide="ignore", under="ignore"):
        log_mu = np.log(mu)
        pmf = [np.exp(h * log_mu - mu - math.lgamma(h + 1.0)) if h else np.exp(-mu)
               for h in range(num_hits - 1)]
    last = np.maximum(0.0, 1.0 - np.sum(pmf, axis=0))
    return np.stack(pmf + [last])


def _poisson_max_count(rate: float, tail_eps: float) -> int:
    """Smallest ``C`` with ``P(Y > C) <= tail_eps`` for ``Y ~ Poisson(rate)`` (float64)."""
    if not rate > 0:
        return 0
    hi = int(math.ceil(rate + 12.0 * math.sqrt(rate) + 40.0))
    upper = 1.0 - np.cumsum(_lumped_poisson(rate, hi + 2)[:-1])  # P(Y > c), c = 0 .. hi
    return int(np.argmax(upper <= tail_eps))


def _ball_volume(r: np.ndarray, dims: int) -> np.ndarray:
    return math.pi ** (dims / 2) * r**dims / math.gamma(dims / 2 + 1)


def _distances(size: int, dims: int, centre: int) -> np.ndarray:
    ax = np.arange(size) - centre
    grids = np.meshgrid(*([ax] * dims), indexing="ij")
    return np.sqrt(sum(g.astype(np.float64) ** 2 for g in grids))


class HitModel(eqx.Module):
    """A translation-invariant discrete hit model on a cubic grid of ``N^d`` cells.

    An agent in cell ``c`` with the source in cell ``s != c`` receives ``h in {0, ..., H-1}``
    hits with probability ``P(h | s - c)``, tabulated over every offset (``(2N - 1)^d``
    entries); with the agent on the source (``s = c``) there is no hit, the source is found.
    Build it with :meth:`otto` (the POMDP of OTTO, Loisy & Eloy 2022) or :meth:`from_scenario`
    (an :class:`~infomarl.plumes.IsotropicPlume` with a :class:`~infomarl.plumes.PoissonSensor`
    on a grid of cells ``spacing`` metres wide).

    Attributes:
        log_table: ``[H, (2N+1)^d]`` ``log P(h | offset)``; offset ``o = s - c`` sits at index
            ``o + N`` (offsets beyond ``+-(N-1)``, a one-cell pad, are never used by an agent
            on the grid); ``-inf`` at offset 0 (the agent's own cell).
        prob_table: ``exp(log_table)``.
        cond_entropy: ``[(2N+1)^d]`` entropy (nats) of the outcome given the offset (0 at
            offset 0, where the outcome "found" is certain).
        initial_hit_probs: ``[H]`` distribution of the initial hit (0 for ``h = 0``).
        grid_size: ``N`` (odd, static).
        num_hits: ``H`` (static).
        dims: ``d`` (static).
    """

    log_table: Array
    prob_table: Array
    cond_entropy: Array
    initial_hit_probs: Array
    grid_size: int = eqx.field(static=True)
    num_hits: int = eqx.field(static=True)
    dims: int = eqx.field(static=True)

    @classmethod
    def otto(cls, dims: int = 2, lambda_over_dx: float = 3.0, r_dt: float = 2.0, *,
             grid_size: int | None = None, num_hits: int | None = None) -> HitModel:
        """OTTO's source-tracking POMDP (``otto/classes/sourcetracking.py``, Euclidean norm).

        Hits are Poisson with mean :func:`otto_mean_hits`, lumped at ``H - 1``; by default
        ``H = ceil(mu(1) + sqrt(mu(1))) + 1`` and ``N`` is the smallest odd size such that,
        after any initial hit ``h >= 1``, the source lies outside a ball of diameter ``N`` with
        probability < 1e-3. The initial hit ``h0 >= 1`` has probability proportional to
        ``sum_r P(h0 | mu(r)) * (volume of the shell of radius r)``, ``r = 1 .. 1000 lambda``.

        Args:
            dims: 1, 2 or 3.
            lambda_over_dx: plume length scale in cells (>= 1).
            r_dt: source emission rate times the time step (> 0).
            grid_size: ``N`` (odd, >= 3); ``None`` for the automatic size.
            num_hits: ``H`` (>= 2); ``None`` for the automatic value.

        Raises:
            ValueError: parameters out of range, an even or too small grid, or ``H`` so large
                that the top hit values have zero probability.

        Example:
            >>> m = HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)
            >>> m.grid_size, m.num_hits
            (19, 4)
        """
        dims, lam, rate = _check_otto_params(dims, lambda_over_dx, r_dt)
        mu1 = float(otto_mean_hits(dims, lam, rate, 1.0))
        if num_hits is None:
            num_hits = int(math.ceil(mu1 + math.sqrt(mu1))) + 1
        else:
            num_hits = check_positive_int("num_hits", num_hits)
            if num_hits < 2:
                raise ValueError(f"`num_hits` must be >= 2, got {num_hits}")
            if np.all(_lumped_poisson(mu1, num_hits)[-1] < 1e-10):
                raise ValueError(f"`num_hits` = {num_hits} is too large: hit values near "
                                 f"{num_hits - 1} have zero probability (mu(1) = {mu1:.3g})")
        r = np.arange(1, int(1000 * lam), dtype=np.float64)
        shell = _ball_volume(r + 0.5, dims) - _ball_volume(r - 0.5, dims)
        p_hit_r = _lumped_poisson(otto_mean_hits(dims, lam, rate, r), num_hits)  # [H, R]
        weighted = p_hit_r[1:] * shell  # h >= 1
        init = np.concatenate([[0.0], weighted.sum(-1)])
        init = init / init.sum()
        auto = 0
        for row in weighted:
            ball = np.cumsum(row) / np.sum(row)
            auto = max(auto, 2 * (int(np.argmax(1.0 - ball < _P_SOURCE_OUT)) + 1) + 1)
        if grid_size is None:
            grid_size = auto
        else:
            grid_size = check_positive_int("grid_size", grid_size)
            if grid_size < 3 or grid_size % 2 == 0:
                raise ValueError(f"`grid_size` must be odd and >= 3 (the agent starts in the "
                                 f"centre cell), got {grid_size}")
        n = grid_size
        mu = otto_mean_hits(dims, lam, rate, _distances(2 * n + 1, dims, n))
        table = _lumped_poisson(mu, num_hits)
        return cls._from_table(table, init, n, dims)

    @classmethod
    def from_scenario(cls, scenario: Scenario, grid_size: int, spacing: float, *,
                      num_hits: int | None = None, log_rate: float | None = None) -> HitModel:
        """The hit model of a ``Scenario`` (``PoissonSensor``) on cells ``spacing`` m wide.

        The plume must be translation invariant (``IsotropicPlume`` is, wind included): the
        expected count of an agent at offset ``-o`` from the source is
        ``sensor.rate(plume.mean(source at 0, -o * spacing))`` with the source's ``log_rate``
        (default: the prior mean). Counts are lumped at ``H - 1`` (default: the smallest
        ``H`` with ``P(y >= H - 1) < 1e-3`` at one cell from the source, at least 2). The
        initial hit is drawn as in :meth:`otto` from the shells of the grid itself.

        Args:
            scenario: a ``Scenario`` with a ``PoissonSensor``.
            grid_size: ``N`` (odd, >= 3).
            spacing: cell size (m, > 0).
            num_hits: ``H`` (>= 2) or ``None``.
            log_rate: the source's log emission rate, or ``None`` for the prior mean.
        """
        if not isinstance(scenario, Scenario):
            raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
        if not isinstance(scenario.sensor, PoissonSensor):
            raise TypeError("`scenario.sensor` must be a PoissonSensor for a hit model, got "
                            f"{type(scenario.sensor).__name__}")
        n = check_positive_int("grid_size", grid_size)
        if n < 3 or n % 2 == 0:
            raise ValueError(f"`grid_size` must be odd and >= 3, got {grid_size}")
        if not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"`spacing` must be finite and > 0, got {spacing!r}")
        lr = float(scenario.prior.log_rate_mean) if log_rate is None else float(log_rate)
        ax = (np.arange(2 * n + 1) - n) * float(spacing)
        offsets = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1)  # [2N+1, 2N+1, 2]
        src = SourceParams(jnp.zeros(()), jnp.zeros(()), jnp.asarray(lr))
        rate = np.asarray(scenario.sensor.rate(scenario.plume.mean(src, jnp.asarray(-offsets))),
                          np.float64)
        if num_hits is None:
            mu1 = float(max(rate[n - 1, n], rate[n + 1, n], rate[n, n - 1], rate[n, n + 1]))
            num_hits = 2
            while _lumped_poisson(mu1, num_hits + 1)[-1] >= 1e-3 and num_hits < 64:
                num_hits += 1
        else:
            num_hits = check_positive_int("num_hits", num_hits)
            if num_hits < 2:
                raise ValueError(f"`num_hits` must be >= 2, got {num_hits}")
        table = _lumped_poisson(rate, num_hits)
        inner = table[:, 1:-1, 1:-1].reshape(num_hits, -1)
        init = inner[:, np.arange(inner.shape[1]) != inner.shape[1] // 2].sum(-1)
        init[0] = 0.0
        if init.sum() <= 0:
            raise ValueError("the scenario gives no hit anywhere on the grid; enlarge "
                             "`spacing` or `grid_size`")
        return cls._from_table(table, init / init.sum(), n, 2)

    @classmethod
    def _from_table(cls, table: np.ndarray, init: np.ndarray, n: int, dims: int) -> HitModel:
        centre = (n,) * dims
        with np.errstate(divide="ignore"):
            log_table = np.log(table)
        log_table[(slice(None),) + centre] = -np.inf
        table = np.exp(log_table)
        cond = -np.sum(np.where(table > 0, table * np.log(np.where(table > 0, table, 1.0)),
                                0.0), 0)
        cond[centre] = 0.0
        dt = _float()
        return cls(jnp.asarray(log_table, dt), jnp.asarray(table, dt), jnp.asarray(cond, dt),
                   jnp.asarray(init, dt),
                   int(n), int(table.shape[0]), int(dims))

    # -- per-cell views -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """The grid ``(N,) * d``."""
        return (self.grid_size,) * self.dims

    @property
    def centre(self) -> tuple[int, ...]:
        """The centre cell ``(N // 2,) * d``."""
        return (self.grid_size // 2,) * self.dims

    def _slice(self, table: Array, cell: Array, pad: int = 0) -> Array:
        n = self.grid_size
        start = [n - cell[i] - pad for i in range(self.dims)]
        lead = table.shape[:table.ndim - self.dims]
        return jax.lax.dynamic_slice(table, [0] * len(lead) + start,
                                     lead + (n + 2 * pad,) * self.dims)

    def windows(self, cell: ArrayLike) -> tuple[Array, Array, Array]:
        """The tables around ``cell`` padded by one cell: ``(log P, P, cond_entropy)``,
        ``[H, N+2, ...]`` / ``[N+2, ...]``. The view of a neighbour ``cell + delta``
        (``delta`` a move) is the static slice starting at ``1 - delta`` of size ``N``."""
        cell = jnp.asarray(cell, jnp.int32)
        return (self._slice(self.log_table, cell, 1), self._slice(self.prob_table, cell, 1),
                self._slice(self.cond_entropy, cell, 1))

    def hit_likelihood(self, cell: ArrayLike) -> Array:
        """``P(h | source in s, agent in cell)``: ``[H, N, ..., N]`` (0 at ``cell``)."""
        return self._slice(self.prob_table, jnp.asarray(cell, jnp.int32))

    def hit_log_likelihood(self, cell: ArrayLike) -> Array:
        """``log P(h | source in s, agent in cell)``: ``[H, N, ..., N]`` (``-inf`` at ``cell``).

        Args:
            cell: the agent's cell, int ``[d]``.
        """
        return self._slice(self.log_table, jnp.asarray(cell, jnp.int32))

    def hit_log_likelihood_of(self, cell: ArrayLike, hit: ArrayLike) -> Array:
        """``log P(hit | source in s, agent in cell)`` for one hit: ``[N, ..., N]``."""
        cell = jnp.asarray(cell, jnp.int32)
        n = self.grid_size
        start = [jnp.asarray(hit, jnp.int32)] + [n - cell[i] for i in range(self.dims)]
        return jax.lax.dynamic_slice(self.log_table, start, (1,) + self.shape)[0]

    def conditional_entropy(self, cell: ArrayLike) -> Array:
        """Entropy (nats) of the outcome at ``cell`` given each source cell: ``[N, ..., N]``."""
        return self._slice(self.cond_entropy, jnp.asarray(cell, jnp.int32))

    def sample_hit(self, key: PRNGKey, source: ArrayLike, cell: ArrayLike) -> Array:
        """A hit ``h ~ P(h | source - cell)`` (int32; meaningless when ``cell == source``)."""
        source, cell = jnp.asarray(source, jnp.int32), jnp.asarray(cell, jnp.int32)
        idx = tuple(source - cell + self.grid_size)
        logits = self.log_table[(slice(None),) + idx]
        logits = jnp.where(jnp.all(source == cell), 0.0, logits)
        return jax.random.categorical(key, logits).astype(jnp.int32)

    def initial_log_belief(self) -> Array:
        """``[H, N, ..., N]``: the belief after each initial hit in the centre cell (log)."""
        lt = self.hit_log_likelihood(jnp.asarray(self.centre))
        return lt - logsumexp(lt, axis=tuple(range(1, self.dims + 1)), keepdims=True)


# =============================================================================================
# The grid belief
# =============================================================================================
def _normalize(log_p: Array) -> Array:
    norm = logsumexp(log_p)
    return log_p - jnp.where(jnp.isfinite(norm), norm, 0.0)


class GridBelief(eqx.Module):
    """The exact posterior over the cells of a regular grid (optionally times a log-rate axis).

    Atom ``(i_1, ..., i_d[, r])`` sits at position ``lo + i * spacing`` (m, or cells for a
    :class:`HitModel`) with log emission rate ``log_rates[r]`` when a rate axis is present.
    Same interface as :class:`~infomarl.inference.ParticleBelief` for the information utilities
    and planners: :meth:`mean`, :meth:`cov`, :meth:`entropy`, :meth:`sample`, :meth:`update`,
    :meth:`expected_information_gain` (exact for discrete outcomes). Stack many beliefs (one
    per agent or episode) with a leading axis of ``log_probs`` and ``jax.vmap`` the methods.

    Attributes:
        log_probs: ``[*shape]`` or ``[*shape, R]`` normalized log-probabilities (``-inf`` =
            excluded).
        lo: position of cell 0 per axis (static tuple, length ``d``).
        spacing: cell size per axis (static tuple).
        log_rates: the ``R`` log-rate values (static tuple) or ``None``.
    """

    log_probs: Array
    lo: tuple = eqx.field(static=True)
    spacing: tuple = eqx.field(static=True)
    log_rates: tuple | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if len(self.lo) != len(self.spacing) or not 1 <= len(self.lo) <= 3:
            raise ValueError(f"`lo` and `spacing` must have one entry per axis (1-3), got "
                             f"{self.lo!r} and {self.spacing!r}")
        need = len(self.lo) + (self.log_rates is not None)
        if jnp.ndim(self.log_probs) < need:
            raise ValueError(f"`log_probs` must have at least {need} axes, got shape "
                             f"{jnp.shape(self.log_probs)}")
        if is_concrete(self.log_probs) and jnp.ndim(self.log_probs) == need:
            lp = np.asarray(self.log_probs)
            if np.any(np.isnan(lp)) or np.any(lp == np.inf) or not np.any(np.isfinite(lp)):
                raise ValueError("`log_probs` must be finite or -inf with at least one finite "
                                 "entry")

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def uniform(cls, shape, *, lo=None, spacing=None, log_rates=None,
                exclude=None) -> GridBelief:
        """A uniform belief over a grid of ``shape`` cells (cell indices as positions).

        Args:
            shape: cells per axis, 1-3 axes.
            lo: position of cell 0 per axis (default 0).
            spacing: cell size per axis (default 1).
            log_rates: optional log-rate values (a uniform rate axis).
            exclude: optional cell ``[d]`` given probability 0 (e.g. the start cell).
        """
        shape = tuple(check_positive_int("shape", s) for s in np.atleast_1d(shape).tolist())
        if not 1 <= len(shape) <= 3:
            raise ValueError(f"`shape` must have 1-3 axes, got {shape}")
        d = len(shape)
        lo = (0.0,) * d if lo is None else tuple(float(v) for v in np.broadcast_to(lo, (d,)))
        spacing = (1.0,) * d if spacing is None else tuple(
            float(v) for v in np.broadcast_to(spacing, (d,)))
        if not all(s > 0 and math.isfinite(s) for s in spacing):
            raise ValueError(f"`spacing` must be finite and > 0, got {spacing}")
        rates = None if log_rates is None else tuple(float(v) for v in np.ravel(log_rates))
        full = shape + ((len(rates),) if rates is not None else ())
        lp = np.zeros(full)
        if exclude is not None:
            cell = tuple(int(c) for c in np.ravel(exclude))
            if len(cell) != d or not all(0 <= c < s for c, s in zip(cell, shape, strict=True)):
                raise ValueError(f"`exclude` must be a cell inside the grid {shape}, got {cell}")
            lp[cell] = -np.inf
        lp = lp - np.log(np.sum(np.exp(lp)))
        return cls(jnp.asarray(lp, _float()), lo, spacing, rates)

    @classmethod
    def from_prior(cls, scenario: Scenario, shape, *, log_rates=None) -> GridBelief:
        """The prior of a ``Scenario`` on a grid of cell centres over its box.

        Args:
            scenario: the ``Scenario``; its ``prior`` box is split into ``shape = (nx, ny)``
                cells (positions are the cell centres, m).
            shape: cells per axis (2 axes).
            log_rates: the values of the log-rate axis, weighted by the Gaussian prior density,
                or ``None`` for one value, the prior mean (a rate axis of size 1). The belief
                always has a rate axis, so :meth:`mean` is ``[3]`` ``(x, y, log_rate)`` as for
                a ``ParticleBelief``.
        """
        if not isinstance(scenario, Scenario):
            raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
        shape = tuple(check_positive_int("shape", s) for s in np.atleast_1d(shape).tolist())
        if len(shape) != 2:
            raise ValueError(f"`shape` must be (nx, ny) for a Scenario, got {shape}")
        lo, hi = np.asarray(scenario.prior.lo), np.asarray(scenario.prior.hi)
        spacing = (hi - lo) / np.asarray(shape)
        start = lo + 0.5 * spacing
        if log_rates is None:
            log_rates = [float(scenario.prior.log_rate_mean)]
        rates = np.ravel(np.asarray(log_rates, np.float64))
        if rates.size == 0 or not np.all(np.isfinite(rates)):
            raise ValueError("`log_rates` must be finite and non-empty")
        m, s = float(scenario.prior.log_rate_mean), float(scenario.prior.log_rate_std)
        lr = -0.5 * ((rates - m) / s) ** 2
        lp = np.broadcast_to(lr, shape + (rates.size,))
        lp = lp - np.log(np.sum(np.exp(lp)))
        return cls(jnp.asarray(lp, _float()), tuple(start.tolist()), tuple(spacing.tolist()),
                   tuple(rates.tolist()))

    # -- geometry ----------------------------------------------------------------------------
    @property
    def dims(self) -> int:
        """``d``, the number of spatial axes (static)."""
        return len(self.lo)

    @property
    def has_rate_axis(self) -> bool:
        """Whether the last axis of ``log_probs`` is a log-rate axis (static)."""
        return self.log_rates is not None

    @property
    def shape(self) -> tuple[int, ...]:
        """The spatial grid shape ``(n_1, ..., n_d)`` (static)."""
        k = self.dims + self.has_rate_axis
        return tuple(self.log_probs.shape[-k:][: self.dims])

    @property
    def num_atoms(self) -> int:
        """Cells times rate values (static)."""
        k = self.dims + self.has_rate_axis
        return int(np.prod(self.log_probs.shape[-k:]))

    def positions(self) -> Array:
        """Cell positions ``[*shape, d]`` (m, or cell indices for ``lo = 0, spacing = 1``)."""
        axes = [self.lo[i] + self.spacing[i] * jnp.arange(n, dtype=_float())
                for i, n in enumerate(self.shape)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)

    def atoms(self) -> Array:
        """Every atom as a row ``[M, D]``: position (``d``) then, with a rate axis, log rate."""
        pos = self.positions()
        if not self.has_rate_axis:
            return pos.reshape(-1, self.dims)
        r = jnp.asarray(self.log_rates, _float())
        pos = jnp.broadcast_to(pos[..., None, :], self.shape + (len(self.log_rates), self.dims))
        rates = jnp.broadcast_to(r, self.shape + (len(self.log_rates),))[..., None]
        return jnp.concatenate([pos, rates], -1).reshape(-1, self.dims + 1)

    # -- summaries ---------------------------------------------------------------------------
    def probs(self) -> Array:
        """Probabilities, the shape of ``log_probs``, summing to 1 (one pass of ``exp``)."""
        e = jnp.exp(self.log_probs - jax.lax.stop_gradient(jnp.max(self.log_probs)))
        return e / jnp.sum(e)

    def mean(self) -> Array:
        """Posterior mean ``[D]``: position (``d``) then, with a rate axis, log rate."""
        return jnp.einsum("m,md->d", self.probs().reshape(-1), self.atoms())

    def cov(self) -> Array:
        """Posterior covariance ``[D, D]`` (exact over the atoms)."""
        w = self.probs().reshape(-1)
        x = self.atoms() - self.mean()
        return jnp.einsum("m,md,me->de", w, x, x)

    def entropy(self) -> Array:
        """Shannon entropy of the atom probabilities (nats, scalar; ``log2`` for bits)."""
        p = self.probs()
        return -jnp.sum(xlogy(p, p))

    def ess(self) -> Array:
        """``1 / sum p^2``: the effective number of atoms (scalar)."""
        return 1.0 / jnp.sum(self.probs() ** 2)

    def sample_indices(self, key: PRNGKey, num_samples: int) -> Array:
        """``num_samples`` flat atom indices drawn from the belief, int32 ``[n]``.

        Inverse-CDF sampling: one uniform per draw (``O(M + n log M)``).
        """
        num_samples = check_positive_int("num_samples", num_samples)
        w = jnp.exp(_normalize(self.log_probs).reshape(-1))
        cdf = jnp.cumsum(w)
        u = jax.random.uniform(key, (num_samples,), cdf.dtype) * cdf[-1]
        last = w.shape[0] - 1 - jnp.argmax(w[::-1] > 0)  # never a trailing zero-mass atom
        idx = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), last)
        return idx.astype(jnp.int32)

    def sample(self, key: PRNGKey, num_samples: int) -> Array:
        """``num_samples`` atoms drawn from the belief: ``[n, D]`` (rows as :meth:`atoms`)."""
        return self.atoms()[self.sample_indices(key, num_samples)]

    def sample_cells(self, key: PRNGKey, num_samples: int) -> Array:
        """``num_samples`` cells drawn from the belief: int32 ``[n, d]`` grid indices."""
        idx = self.sample_indices(key, num_samples)
        k = self.dims + self.has_rate_axis
        full = jnp.stack(jnp.unravel_index(idx, self.log_probs.shape[-k:]), -1)
        return full[:, : self.dims].astype(jnp.int32)

    def to_particles(self) -> ParticleBelief:
        """The same distribution as a ``ParticleBelief`` with one particle per atom.

        Needs a 2-D grid with a rate axis (a belief of :meth:`from_prior`); zero-probability
        atoms get ``-inf`` log-weights.
        """
        if self.dims != 2 or not self.has_rate_axis:
            raise ValueError("to_particles needs a 2-D grid with a log-rate axis "
                             "(GridBelief.from_prior)")
        return _to_particles(self)

    # -- likelihoods -------------------------------------------------------------------------
    def _check_model(self, model) -> None:
        if isinstance(model, HitModel):
            if self.has_rate_axis or self.shape != model.shape:
                raise ValueError(f"a HitModel on {model.shape} cells needs a GridBelief of "
                                 f"shape {model.shape} without rate axis, got "
                                 f"{self.log_probs.shape}")
        elif isinstance(model, Scenario):
            if self.dims != 2 or not self.has_rate_axis:
                raise ValueError("a Scenario needs a 2-D GridBelief with a log-rate axis "
                                 "(GridBelief.from_prior)")
        else:
            raise TypeError(f"`model` must be a HitModel or a Scenario, got "
                            f"{type(model).__name__}")

    def _scenario_means(self, scenario: Scenario, xy: Array) -> Array:
        """Mean signal of every atom at positions ``xy[..., 2]``: ``[..., *atom_shape]``."""
        a = self.atoms()
        params = SourceParams(a[:, 0], a[:, 1], a[:, 2])
        means = jax.vmap(lambda p: scenario.mean(p, xy))(params)  # [M, ...]
        k = self.dims + 1
        return jnp.moveaxis(means, 0, -1).reshape(xy.shape[:-1] + self.log_probs.shape[-k:])

    def log_likelihood(self, model, where: ArrayLike, y: ArrayLike) -> Array:
        """``log p(y | atom)`` of one measurement for every atom (shape of ``log_probs``).

        Args:
            model: a :class:`HitModel` (``where`` a cell, int ``[d]``; ``y`` a hit count; the
                agent's own cell gets ``-inf``: the source is not there) or a ``Scenario``
                (``where`` a position ``[2]`` in m; ``y`` the sensor's measurement).
            where: see ``model``.
            y: the measurement.
        """
        self._check_model(model)
        if isinstance(model, HitModel):
            cell = jnp.asarray(where, jnp.int32)
            hit = jnp.clip(jnp.asarray(y, jnp.int32), 0, model.num_hits - 1)
            return model.hit_log_likelihood_of(cell, hit)
        xy = jnp.asarray(where, _float())
        means = self._scenario_means(model, xy)
        return model.sensor.log_likelihood(jnp.asarray(y, _float()), means)

    def update(self, model, where: ArrayLike, y: ArrayLike,
               mask: ArrayLike | None = None) -> GridBelief:
        """Bayes' rule for one measurement, or ``K`` (``where[K, .]``, ``y[K]``) at once.

        Exact: ``log p'(atom) = log p(atom) + sum_k log p(y_k | atom, where_k) - log Z``. A
        measurement that every atom finds impossible leaves the belief unchanged.

        Args:
            model: a :class:`HitModel` or a ``Scenario`` (see :meth:`log_likelihood`).
            where: cell(s) ``[d]`` / ``[K, d]`` (hit model) or position(s) ``[2]`` /
                ``[K, 2]`` (m, scenario).
            y: measurement(s), ``[]`` or ``[K]``.
            mask: optional bool ``[K]``; ``False`` entries are ignored.

        Returns:
            The posterior ``GridBelief`` (normalized).
        """
        self._check_model(model)
        where = jnp.asarray(where)
        y = jnp.asarray(y)
        if is_concrete(where, y, mask):
            width = model.dims if isinstance(model, HitModel) else 2
            keep = np.ones(y.shape, bool) if mask is None else np.broadcast_to(
                np.asarray(mask, bool), y.shape)
            if where.shape[-1:] != (width,) or where.ndim > 2 or y.shape != where.shape[:-1]:
                raise ValueError(f"`where` must be [{width}] or [K, {width}] and `y` [] or "
                                 f"[K], got shapes {where.shape} and {y.shape}")
            if isinstance(model, HitModel):
                w = np.asarray(where)[keep]
                if not np.all((w >= 0) & (w < model.grid_size)):
                    raise ValueError(f"`where` must be cells inside the grid, got {w!r}")
                yy = np.asarray(y)[keep]
                if not np.all((yy >= 0) & (yy < model.num_hits) & (yy == np.round(yy))):
                    raise ValueError(f"`y` must be hits in 0..{model.num_hits - 1}, got {yy!r}")
            else:
                model.check_inputs(np.asarray(where)[keep], np.asarray(y)[keep])
        if where.ndim == 1:
            where, y = where[None], y[None]
        if mask is None:
            mask = jnp.ones(where.shape[:1], bool)
        return _update(self, model, where, y, jnp.reshape(jnp.asarray(mask, bool), (-1,)))

    def exclude(self, cells: ArrayLike) -> GridBelief:
        """The belief given that the source is in none of ``cells`` (int ``[d]`` / ``[K, d]``)."""
        cells = jnp.atleast_2d(jnp.asarray(cells, jnp.int32))
        lp = self.log_probs
        for k in range(cells.shape[0]):
            lp = lp.at[tuple(cells[k])].set(-jnp.inf)
        norm = logsumexp(lp)
        lp = jnp.where(jnp.isfinite(norm), lp - norm, self.log_probs)
        return GridBelief(lp, self.lo, self.spacing, self.log_rates)

    # -- expected information gain -----------------------------------------------------------
    def outcome_probabilities(self, model: HitModel, cells: ArrayLike) -> tuple[Array, Array]:
        """Joint outcome distribution of agents in ``cells`` (int ``[K, d]``), hit model.

        Each agent's outcome is a hit ``0 .. H-1`` or ``H`` = "found" (the source is in its
        cell). Returns ``(joint, outcome_probs)``: ``joint[o_1, ..., o_K, *shape] =
        p(atom) prod_k P(o_k | atom, cell_k)`` (``[(H+1)]*K + shape``) and its sum over the
        atoms, ``p(o_1, ..., o_K)``.
        """
        p = self.probs()
        cells = jnp.asarray(cells, jnp.int32)
        q = p
        for k in range(cells.shape[0]):
            lik = model.hit_likelihood(cells[k])  # [H, *shape]
            found = jnp.zeros(model.shape, p.dtype).at[tuple(cells[k])].set(1.0)
            lik = jnp.concatenate([lik, found[None]], 0)
            q = q[..., None, *([slice(None)] * self.dims)] * lik
        axes = tuple(range(q.ndim - self.dims, q.ndim))
        return q, jnp.sum(q, axes)

    def _hit_eig(self, model: HitModel, sets: Array) -> Array:
        p = self.probs()

        def one(cells):
            _, po = self.outcome_probabilities(model, cells)
            h_out = -jnp.sum(xlogy(po, po))
            h_cond = sum(jnp.sum(p * model.conditional_entropy(cells[k]))
                         for k in range(cells.shape[0]))
            return jnp.maximum(h_out - h_cond, 0.0)

        return jax.vmap(one)(sets)

    def _scenario_eig(self, scenario: Scenario, sets: Array, num_values: int
                      ) -> tuple[Array, Array]:
        sensor = scenario.sensor
        p = self.probs()
        values = jnp.arange(num_values, dtype=_float())

        def one(xy):  # xy [J, 2]
            means = self._scenario_means(scenario, xy)  # [J, *atoms]
            if isinstance(sensor, PoissonSensor):
                rate = sensor.rate(means)
                lik = jnp.exp(jax.vmap(lambda v: sensor.log_likelihood(v, means))(values))
                del rate
            else:
                pd = sensor.detection_probability(means)
                lik = jnp.stack([1.0 - pd, pd])  # [2, J, *atoms]
            q = p
            h_cond = 0.0
            for j in range(xy.shape[0]):
                lj = lik[:, j]
                h_cond = h_cond - jnp.sum(p * jnp.sum(xlogy(lj, lj), 0))
                q = q[..., None, *([slice(None)] * (self.dims + 1))] * lj
            po = jnp.sum(q, tuple(range(q.ndim - self.dims - 1, q.ndim)))
            # Conditional entropy restricted to the summed outcomes: the truncated sum below
            # equals the particle exact sum (same truncation, tail reported separately).
            eig = -jnp.sum(xlogy(po, po)) - h_cond
            return jnp.maximum(eig, 0.0), jnp.clip(1.0 - jnp.sum(po), 0.0, 1.0)

        return jax.vmap(one)(sets)

    def expected_information_gain(self, key: PRNGKey, scenario, candidates: ArrayLike,
                                  num_outcomes: int = 64, *, joint: bool = False,
                                  max_count: int | None = None,
                                  tail_eps: float = POISSON_TAIL_EPS):
        """Exact expected information gain (nats) of a measurement at each candidate.

        ``EIG(c) = H(outcome at c) - E_atom H(outcome at c | atom)``, an exact sum over the
        atoms and the outcomes: for a :class:`HitModel` the outcomes are the hits ``0..H-1``
        and "found" (the source in the candidate cell, which ends a search), so
        ``H(belief) - EIG`` is infotaxis' expected entropy after the move; for a ``Scenario``
        with a ``PoissonSensor`` (counts ``0..C``, ``C`` as in
        :func:`infomarl.inference.information.expected_information_gain`, the left-out mass in
        ``tail_mass``) or a ``ThresholdSensor``, the sensor's outcomes, equal to the particle
        belief's exact sum on the same atoms. Other sensors fall back to the particle Monte
        Carlo estimate on :meth:`to_particles` (then ``key`` and ``num_outcomes`` matter).

        Args:
            key: PRNG key (Monte Carlo fallback only).
            scenario: a :class:`HitModel` or a ``Scenario``.
            candidates: ``[K, d]`` cells (hit model, int) or ``[K, 2]`` positions (m); with
                ``joint=True``, ``[K, .]`` is one set measured together (``[B, K, .]``:
                ``B`` sets).
            num_outcomes: Monte Carlo outcomes (fallback only).
            joint: treat ``candidates`` as joint sets.
            max_count: Poisson truncation ``C`` (static; needed under ``jit``).
            tail_eps: Poisson tail left out when ``max_count`` is ``None``.

        Returns:
            An ``EIGResult(eig, stderr, tail_mass)``: ``[K]``, ``[]`` or ``[B]``; ``stderr``
            is 0 (exact).

        Example:
            >>> m = HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)
            >>> b = GridBelief(m.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
            >>> res = b.expected_information_gain(None, m, jnp.array([[8, 9], [10, 9]]))
            >>> bool(jnp.allclose(res.eig[0], res.eig[1], atol=1e-5))  # symmetric moves
            True
        """
        from infomarl.inference.information import EIGResult, expected_information_gain

        self._check_model(scenario)
        if not isinstance(joint, bool):
            raise TypeError(f"`joint` must be a bool, got {joint!r}")
        width = scenario.dims if isinstance(scenario, HitModel) else 2
        cand = jnp.asarray(candidates)
        shape = cand.shape
        ok = (len(shape) in (2, 3) if joint else len(shape) == 2) and shape[-1:] == (width,)
        if not ok or 0 in shape:
            raise ValueError(f"`candidates` must be [K, {width}]" + (" or [B, K, {width}]"
                             if joint else "") + f", got shape {shape}")
        if joint:
            sets = cand[None] if len(shape) == 2 else cand
            out_shape = () if len(shape) == 2 else shape[:1]
        else:
            sets, out_shape = cand[:, None], shape[:1]
        if isinstance(scenario, HitModel):
            if not jnp.issubdtype(cand.dtype, jnp.integer):
                raise TypeError(f"`candidates` must be integer cells for a HitModel, got "
                                f"{cand.dtype}")
            if is_concrete(cand) and not bool(np.all((np.asarray(cand) >= 0)
                                                     & (np.asarray(cand) < scenario.grid_size))):
                raise ValueError("`candidates` must be cells inside the grid")
            eig = _hit_eig(self, scenario, sets.astype(jnp.int32))
            zero = jnp.zeros_like(eig)
            return EIGResult(eig.reshape(out_shape), zero.reshape(out_shape),
                             zero.reshape(out_shape))
        sensor = scenario.sensor
        sets = sets.astype(_float())
        if isinstance(sensor, ThresholdSensor):
            num_values = 2
        elif isinstance(sensor, PoissonSensor):
            if max_count is None:
                if not is_concrete(self.log_probs, sets, scenario):
                    raise ValueError("`max_count` must be given for a PoissonSensor under jit")
                rmax = float(_max_rate(self, scenario, sets.reshape(-1, 2)))
                if not 0.0 < float(tail_eps) < 1.0:
                    raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
                max_count = _poisson_max_count(rmax, float(tail_eps))
            elif isinstance(max_count, bool) or not isinstance(max_count, int | np.integer) \
                    or max_count < 0:
                raise ValueError(f"`max_count` must be a non-negative int, got {max_count!r}")
            num_values = int(max_count) + 1
        else:
            return expected_information_gain(key, self.to_particles(), scenario, candidates,
                                             num_outcomes, joint=joint)
        eig, tail = _scenario_eig(self, scenario, sets, num_values)
        return EIGResult(eig.reshape(out_shape), jnp.zeros_like(eig).reshape(out_shape),
                         tail.reshape(out_shape))


@jax.jit
def _update(belief: GridBelief, model, where: Array, y: Array, mask: Array) -> GridBelief:
    ll = jax.vmap(lambda w, v: belief.log_likelihood(model, w, v))(where, y)
    ll = jnp.where(jnp.reshape(mask, (-1,) + (1,) * (ll.ndim - 1)), ll, 0.0)
    new = belief.log_probs + jnp.sum(ll, 0)
    norm = logsumexp(new)
    lp = jnp.where(jnp.isfinite(norm), new - norm, belief.log_probs)
    return GridBelief(lp, belief.lo, belief.spacing, belief.log_rates)


@jax.jit
def _hit_eig(belief: GridBelief, model: HitModel, sets: Array) -> Array:
    return belief._hit_eig(model, sets)


@partial(jax.jit, static_argnames=("num_values",))
def _scenario_eig(belief: GridBelief, scenario: Scenario, sets: Array, num_values: int):
    return belief._scenario_eig(scenario, sets, num_values)


@jax.jit
def _max_rate(belief: GridBelief, scenario: Scenario, xy: Array) -> Array:
    rate = scenario.sensor.rate(belief._scenario_means(scenario, xy))
    return jnp.max(jnp.where(jnp.isfinite(belief.log_probs), rate, 0.0))


@jax.jit
def _to_particles(belief: GridBelief) -> ParticleBelief:
    a = belief.atoms()
    return ParticleBelief(SourceParams(a[:, 0], a[:, 1], a[:, 2]),
                          _normalize(belief.log_probs).reshape(-1))
