"""The exact Bayesian posterior over the cells of a regular grid (``GridBelief``).

A grid belief holds ``log p(atom)`` for every cell (times an optional log-rate axis) and
updates it by Bayes' rule exactly. It measures through a :class:`~infomarl.plumes.HitModel`
(OTTO's hit model, cells as positions) or a :class:`~infomarl.plumes.Scenario` (positions in
m), and implements :class:`~infomarl.inference.belief.AbstractBelief`, so
:func:`infomarl.inference.information.expected_information_gain` takes it like particles.
"""

from __future__ import annotations

import math
import warnings
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp, xlogy

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference.belief import POISSON_TAIL_EPS, AbstractBelief, EIGResult, ParticleBelief
from infomarl.plumes import otto as _otto
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["GridBelief", "POISSON_TAIL_EPS"]

# Public names that moved to ``infomarl.plumes`` (old path kept for one release).
_MOVED = {"HitModel": "infomarl.plumes.HitModel",
          "otto_mean_hits": "infomarl.plumes.otto_mean_hits"}


def __getattr__(name: str):
    if name in _MOVED:
        warnings.warn(f"`infomarl.inference.grid.{name}` moved to `{_MOVED[name]}`; import it "
                      "from there (the old path goes in the next release)",
                      DeprecationWarning, stacklevel=2)
        return getattr(_otto, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _float():
    return jnp.result_type(float)


def _normalize(log_p: Array) -> Array:
    norm = logsumexp(log_p)
    return log_p - jnp.where(jnp.isfinite(norm), norm, 0.0)


class GridBelief(AbstractBelief):
    """The exact posterior over the cells of a regular grid (optionally times a log-rate axis).

    Atom ``(i_1, ..., i_d[, r])`` sits at position ``lo + i * spacing`` (m, or cells for a
    :class:`~infomarl.plumes.HitModel`) with log emission rate ``log_rates[r]`` when a rate
    axis is present.
    An :class:`~infomarl.inference.belief.AbstractBelief` like
    :class:`~infomarl.inference.ParticleBelief`, so the information utilities and planners take
    either: :meth:`mean`, :meth:`cov`, :meth:`entropy`, :meth:`to_particles`,
    :meth:`exact_information_gain` (exact for the hit model and for discrete outcomes), plus
    :meth:`sample`, :meth:`update`. Stack many beliefs (one per agent or episode) with a
    leading axis of ``log_probs`` and ``jax.vmap`` the methods.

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
        if isinstance(model, _otto.HitModel):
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
            model: a :class:`~infomarl.plumes.HitModel` (``where`` a cell, int ``[d]``; ``y`` a
                hit count; the agent's own cell gets ``-inf``: the source is not there) or a
                ``Scenario``
                (``where`` a position ``[2]`` in m; ``y`` the sensor's measurement).
            where: see ``model``.
            y: the measurement.
        """
        self._check_model(model)
        if isinstance(model, _otto.HitModel):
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
            model: a :class:`~infomarl.plumes.HitModel` or a ``Scenario`` (see
                :meth:`log_likelihood`).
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
            width = model.dims if isinstance(model, _otto.HitModel) else 2
            keep = np.ones(y.shape, bool) if mask is None else np.broadcast_to(
                np.asarray(mask, bool), y.shape)
            if where.shape[-1:] != (width,) or where.ndim > 2 or y.shape != where.shape[:-1]:
                raise ValueError(f"`where` must be [{width}] or [K, {width}] and `y` [] or "
                                 f"[K], got shapes {where.shape} and {y.shape}")
            if isinstance(model, _otto.HitModel):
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
    def outcome_probabilities(self, model: _otto.HitModel, cells: ArrayLike) -> tuple[Array, Array]:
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

    def _candidate_sets(self, model, candidates: ArrayLike, joint: bool
                        ) -> tuple[Array, tuple[int, ...]]:
        """Candidates as sets ``[S, J, width]`` and the output shape, validated."""
        if not isinstance(joint, bool):
            raise TypeError(f"`joint` must be a bool, got {joint!r}")
        width = model.dims if isinstance(model, _otto.HitModel) else 2
        cand = jnp.asarray(candidates)
        shape = cand.shape
        ok = (len(shape) in (2, 3) if joint else len(shape) == 2) and shape[-1:] == (width,)
        if not ok or 0 in shape:
            raise ValueError(f"`candidates` must be [K, {width}]" + (" or [B, K, {width}]"
                             if joint else "") + f", got shape {shape}")
        if isinstance(model, _otto.HitModel):
            if not jnp.issubdtype(cand.dtype, jnp.integer):
                raise TypeError(f"`candidates` must be integer cells for a HitModel, got "
                                f"{cand.dtype}")
            if is_concrete(cand) and not bool(np.all((np.asarray(cand) >= 0)
                                                     & (np.asarray(cand) < model.grid_size))):
                raise ValueError("`candidates` must be cells inside the grid")
            cand = cand.astype(jnp.int32)
        else:
            cand = cand.astype(_float())
        if joint:
            return (cand[None], ()) if len(shape) == 2 else (cand, shape[:1])
        return cand[:, None], shape[:1]

    def _num_outcomes(self, scenario: Scenario, sets: Array, max_count: int | None,
                      tail_eps: float) -> int | None:
        """How many outcomes ``0..V-1`` the exact sum runs over, from the sensor's
        ``outcome_support`` (``None``: no finite support, e.g. a continuous sensor)."""
        sensor = scenario.sensor
        if not sensor.discrete:
            return None
        bounded = sensor.outcome_support(None, tail_eps)  # a support whatever the mean, if any
        if max_count is not None:
            if isinstance(max_count, bool) or not isinstance(max_count, int | np.integer) \
                    or max_count < 0:
                raise ValueError(f"`max_count` must be a non-negative int, got {max_count!r}")
            return int(max_count) + 1 if bounded is None else min(int(max_count) + 1, bounded)
        if bounded is not None:
            return bounded
        if not 0.0 < float(tail_eps) < 1.0:
            raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
        if not is_concrete(self.log_probs, sets, scenario):
            raise ValueError(f"`max_count` must be given for a {type(sensor).__name__} under "
                             "jit")
        max_mean = float(_max_mean(self, scenario, sets.reshape(-1, 2)))
        return sensor.outcome_support(max_mean, float(tail_eps))

    def exact_information_gain(self, model, candidates: ArrayLike, *, joint: bool = False,
                               max_count: int | None = None,
                               tail_eps: float = POISSON_TAIL_EPS) -> EIGResult | None:
        """Exact expected information gain (nats) of a measurement at each candidate.

        ``EIG(c) = H(outcome at c) - E_atom H(outcome at c | atom)``, an exact sum over the
        atoms and the outcomes. For a :class:`~infomarl.plumes.HitModel` the outcomes are the
        hits ``0..H-1`` and "found" (the source in the candidate cell, which ends a search),
        so ``H(belief) - EIG`` is infotaxis' expected entropy after the move. For a
        ``Scenario`` they are the sensor's outcomes ``0..V-1`` from its ``outcome_support``
        (a detector's two; Poisson counts up to ``max_count``, or cut where the tail at the
        largest mean falls below ``tail_eps``, the left-out mass in ``tail_mass``), the same
        sum as the particle belief's exact path on these atoms; a sensor without a finite
        support (a continuous one) gives ``None``: Monte Carlo on :meth:`to_particles` is
        then the estimate (what
        :func:`~infomarl.inference.information.expected_information_gain` does).

        Args:
            model: a :class:`~infomarl.plumes.HitModel` or a ``Scenario``.
            candidates: ``[K, d]`` cells (hit model, int) or ``[K, 2]`` positions (m); with
                ``joint=True``, ``[K, .]`` is one set measured together (``[B, K, .]``:
                ``B`` sets).
            joint: treat ``candidates`` as joint sets.
            max_count: largest count summed over (static; needed under ``jit`` for counts).
            tail_eps: tail left out of an unbounded support when ``max_count`` is ``None``.

        Returns:
            An ``EIGResult(eig, stderr, tail_mass)`` of shape ``[K]``, ``[]`` or ``[B]``
            (``stderr`` 0: exact), or ``None`` (see above).
        """
        self._check_model(model)
        sets, out_shape = self._candidate_sets(model, candidates, joint)
        if isinstance(model, _otto.HitModel):
            eig = _hit_information_gain(self, model, sets)
            tail = jnp.zeros_like(eig)
        else:
            num_values = self._num_outcomes(model, sets, max_count, tail_eps)
            if num_values is None:
                return None
            eig, tail = _scenario_information_gain(self, model, sets, num_values)
        return EIGResult(eig.reshape(out_shape), jnp.zeros_like(eig).reshape(out_shape),
                         tail.reshape(out_shape))

    def expected_information_gain(self, key: PRNGKey | None, model, candidates: ArrayLike,
                                  num_outcomes: int = 64, *, joint: bool = False,
                                  max_count: int | None = None,
                                  tail_eps: float = POISSON_TAIL_EPS) -> EIGResult:
        """Exact expected information gain (nats) at each candidate: see
        :meth:`exact_information_gain`.

        For a continuous sensor the grid has no exact sum; use
        :func:`infomarl.inference.information.expected_information_gain` (Monte Carlo over
        the grid's atoms). ``key`` and ``num_outcomes`` are not used (the signature follows
        that function).

        Raises:
            ValueError: a ``Scenario`` whose sensor has no finite outcome support.

        Example:
            >>> from infomarl.plumes import HitModel
            >>> m = HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)
            >>> b = GridBelief(m.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
            >>> res = b.expected_information_gain(None, m, jnp.array([[8, 9], [10, 9]]))
            >>> bool(jnp.allclose(res.eig[0], res.eig[1], atol=1e-5))  # symmetric moves
            True
        """
        res = self.exact_information_gain(model, candidates, joint=joint, max_count=max_count,
                                          tail_eps=tail_eps)
        if res is None:
            raise ValueError(f"a GridBelief sums the EIG exactly over discrete outcomes only; "
                             f"for a {type(model.sensor).__name__} use "
                             "infomarl.inference.information.expected_information_gain "
                             "(Monte Carlo over the grid's atoms)")
        return res


@jax.jit
def _update(belief: GridBelief, model, where: Array, y: Array, mask: Array) -> GridBelief:
    ll = jax.vmap(lambda w, v: belief.log_likelihood(model, w, v))(where, y)
    ll = jnp.where(jnp.reshape(mask, (-1,) + (1,) * (ll.ndim - 1)), ll, 0.0)
    new = belief.log_probs + jnp.sum(ll, 0)
    norm = logsumexp(new)
    lp = jnp.where(jnp.isfinite(norm), new - norm, belief.log_probs)
    return GridBelief(lp, belief.lo, belief.spacing, belief.log_rates)



@jax.jit
def _hit_information_gain(belief: GridBelief, model: _otto.HitModel, sets: Array) -> Array:
    """Exact EIG ``[S]`` of each set of cells ``sets[S, J, d]`` under a hit model."""
    p = belief.probs()

    def one(cells):
        _, po = belief.outcome_probabilities(model, cells)
        h_out = -jnp.sum(xlogy(po, po))
        h_cond = sum(jnp.sum(p * model.conditional_entropy(cells[k]))
                     for k in range(cells.shape[0]))
        return jnp.maximum(h_out - h_cond, 0.0)

    return jax.vmap(one)(sets)


@partial(jax.jit, static_argnames=("num_values",))
def _scenario_information_gain(belief: GridBelief, scenario: Scenario, sets: Array,
                               num_values: int) -> tuple[Array, Array]:
    """Exact EIG and left-out outcome mass ``[S]`` of position sets ``sets[S, J, 2]`` over
    the outcomes ``0..num_values-1`` of the scenario's sensor."""
    sensor = scenario.sensor
    p = belief.probs()
    values = jnp.arange(num_values, dtype=_float())
    k = belief.dims + 1

    def one(xy):  # xy [J, 2]
        means = belief._scenario_means(scenario, xy)  # [J, *atoms]
        # the predictive p(y | mean): a CoarsenedSensor's weight divided out
        lik = jnp.exp(jax.vmap(lambda v: sensor.log_likelihood(v, means))(values)
                      / sensor.likelihood_weight)  # [V, J, ...]
        q = p
        h_cond = 0.0
        for j in range(xy.shape[0]):
            lj = lik[:, j]
            h_cond = h_cond - jnp.sum(p * jnp.sum(xlogy(lj, lj), 0))
            q = q[..., None, *([slice(None)] * k)] * lj
        po = jnp.sum(q, tuple(range(q.ndim - k, q.ndim)))
        # Conditional entropy restricted to the summed outcomes: the truncated sum equals the
        # particle exact sum (same truncation, tail reported separately).
        eig = -jnp.sum(xlogy(po, po)) - h_cond
        return jnp.maximum(eig, 0.0), jnp.clip(1.0 - jnp.sum(po), 0.0, 1.0)

    return jax.vmap(one)(sets)


@jax.jit
def _max_mean(belief: GridBelief, scenario: Scenario, xy: Array) -> Array:
    """The largest mean signal at ``xy[n, 2]`` over the atoms of positive probability."""
    means = belief._scenario_means(scenario, xy)
    return jnp.max(jnp.where(jnp.isfinite(belief.log_probs), means, -jnp.inf))


@jax.jit
def _to_particles(belief: GridBelief) -> ParticleBelief:
    a = belief.atoms()
    return ParticleBelief(SourceParams(a[:, 0], a[:, 1], a[:, 2]),
                          _normalize(belief.log_probs).reshape(-1))
