"""OTTO's hit model: a translation-invariant discrete hit model on a cubic grid of cells.

The forward model of the source-tracking POMDP of OTTO (Loisy & Eloy, Proc. R. Soc. A 2022):
hits per step are Poisson with a mean that decays with the distance to the source, lumped at
``H - 1``. Tables are built once on the host in float64; the belief that uses them is
:class:`~infomarl.inference.GridBelief`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from infomarl._validation import check_positive_int
from infomarl.plumes.bessel import k0_float64
from infomarl.plumes.sensors import PoissonSensor
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["HitModel", "otto_mean_hits"]

# OTTO's detector: agent step size over agent radius (``dx / a``).
_DX_OVER_A = 2.0
# Probability that the source lies outside the automatic grid, after any initial hit.
_P_SOURCE_OUT = 1e-3


def _float():
    return jnp.result_type(float)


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
            return rate / math.log(lam * _DX_OVER_A) * k0_float64(r / lam)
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
