"""Matplotlib figures (a leaf module: nothing of infomarl imports it but the top layers).

Figures are built with matplotlib's object API (``matplotlib.figure.Figure``) and written
with its own canvas, so plotting here never touches pyplot's state or switches the user's
backend, and works headless.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

__all__ = ["plot_filter_run", "plot_localization", "posterior_histogram2d", "posterior_kde2d",
           "plot_learning_curves", "new_figure"]


def new_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """``(fig, axes)`` like ``plt.subplots``, without pyplot (no global state, no backend)."""
    grid = {k: kwargs.pop(k) for k in ("squeeze", "sharex", "sharey", "subplot_kw",
                                        "gridspec_kw") if k in kwargs}
    fig = Figure(**kwargs)
    axes = fig.subplots(nrows, ncols, **grid)
    return fig, axes


def _cmap(name: str):
    return matplotlib.colormaps[name]


def posterior_histogram2d(xy: np.ndarray, weights: np.ndarray, bounds: np.ndarray,
                          bins: int = 80) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted 2-D histogram of particle positions, normalized to a maximum of 1.

    Args:
        xy: ``[N, 2]`` particle positions (m).
        weights: ``[N]`` normalized weights.
        bounds: ``[[x_lo, x_hi], [y_lo, y_hi]]`` (m).
        bins: bins per axis.

    Returns:
        ``(density[bins, bins], x_edges, y_edges)`` with ``density`` indexed ``[y, x]``.
    """
    h, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=bounds, weights=weights)
    h = h.T
    return h / max(h.max(), 1e-300), xe, ye


def posterior_kde2d(xy: np.ndarray, weights: np.ndarray, bounds: np.ndarray,
                    bins: int = 200, min_bandwidth: float | None = None,
                    max_points: int = 2000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted Gaussian kernel density of particle positions on a grid, normalized to a
    maximum of 1 — visible at any concentration of the posterior.

    The kernel is Scott's bandwidth (``ESS^(-1/6)`` times the weighted covariance) but at
    least ``min_bandwidth`` m per axis (default: 3 grid cells), so a posterior narrower than
    a pixel still shows as a spot.

    Args:
        xy: ``[N, 2]`` particle positions (m).
        weights: ``[N]`` weights (normalized here).
        bounds: ``[[x_lo, x_hi], [y_lo, y_hi]]`` (m).
        bins: grid cells per axis.
        min_bandwidth: smallest kernel s.d. (m).
        max_points: particles of largest weight used (bounds the cost).

    Returns:
        ``(density[bins, bins], x_centres, y_centres)`` with ``density`` indexed ``[y, x]``.
    """
    bounds = np.asarray(bounds, float)
    w = np.asarray(weights, float)
    w = w / w.sum()
    xy = np.asarray(xy, float)
    if w.size > max_points:
        top = np.argsort(w)[-max_points:]
        xy, w = xy[top], w[top] / w[top].sum()
    mean = w @ xy
    cov = (xy - mean).T @ ((xy - mean) * w[:, None])
    ess = 1.0 / np.sum(w ** 2)
    cell = (bounds[:, 1] - bounds[:, 0]) / bins
    floor = 3.0 * cell if min_bandwidth is None else np.full(2, float(min_bandwidth))
    sd = np.maximum(np.sqrt(np.maximum(np.diag(cov), 0.0)) * ess ** (-1.0 / 6.0), floor)
    xc = np.linspace(bounds[0, 0] + cell[0] / 2, bounds[0, 1] - cell[0] / 2, bins)
    yc = np.linspace(bounds[1, 0] + cell[1] / 2, bounds[1, 1] - cell[1] / 2, bins)
    kx = np.exp(-0.5 * ((xc[None, :] - xy[:, :1]) / sd[0]) ** 2)  # [N, bins]
    ky = np.exp(-0.5 * ((yc[None, :] - xy[:, 1:]) / sd[1]) ** 2)
    dens = (ky * w[:, None]).T @ kx  # [y, x]
    return dens / max(dens.max(), 1e-300), xc, yc


def plot_filter_run(path: str | Path, *, bounds, field, track, values, particles, weights,
                    truth, history, title: str = "") -> Path:
    """The demo figure: posterior map with the measurement track, and the filter's history.

    Args:
        path: PNG file to write.
        bounds: ``[[x_lo, x_hi], [y_lo, y_hi]]`` (m).
        field: ``(X, Y, C)`` grids of the true mean signal (for a light background).
        track: ``[T, 2]`` measurement positions (m).
        values: ``[T]`` measurements.
        particles: ``[N, 3]`` final particles ``(x, y, log_rate)``.
        weights: ``[N]`` their normalized weights.
        truth: ``[3]`` the true source.
        history: dict of ``[T]`` arrays: ``error`` (m), ``sd`` (m), ``information_gain``
            (nats), ``ess``.
        title: figure title.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bounds = np.asarray(bounds)
    fig, axes = new_figure(1, 3, figsize=(16, 5), constrained_layout=True)
    ax = axes[0]
    gx, gy, c = field
    ax.contour(gx, gy, c, levels=np.quantile(c[c > 0], [0.5, 0.9, 0.99]) if np.any(c > 0)
               else 3, colors="0.6", linewidths=0.7)
    dens, xe, ye = posterior_histogram2d(particles[:, :2], weights, bounds)
    mesh = ax.pcolormesh(xe, ye, np.ma.masked_less_equal(dens, 1e-3), cmap="Blues",
                         shading="flat", vmin=0, vmax=1)
    fig.colorbar(mesh, ax=ax, label="normalized posterior of the source location")
    ax.plot(track[:, 0], track[:, 1], "-", color="0.75", lw=0.8, zorder=1)
    sc = ax.scatter(track[:, 0], track[:, 1], c=values, s=9, cmap="YlOrRd", zorder=2,
                    edgecolors="none")
    fig.colorbar(sc, ax=ax, label="measurement")
    mean = np.average(particles, axis=0, weights=weights)
    ax.plot(*truth[:2], "kx", ms=11, mew=2.5, label="true source", zorder=4)
    ax.plot(*mean[:2], "+", color="tab:red", ms=12, mew=2, label="posterior mean", zorder=4)
    ax.set(xlim=bounds[0], ylim=bounds[1], xlabel="x (m)", ylabel="y (m)", aspect="equal",
           title="posterior and measurement track")
    ax.legend(loc="upper right", fontsize=8)

    steps = np.arange(1, len(history["error"]) + 1)
    ax = axes[1]
    ax.semilogy(steps, np.maximum(history["error"], 1e-3), label="|posterior mean - truth| (m)")
    ax.semilogy(steps, np.maximum(history["sd"], 1e-3), "--",
                label="posterior s.d. of position (m)")
    ax.axhline(5.0, color="0.5", lw=0.8, ls=":", label="5 m")
    ax.set(xlabel="measurement", ylabel="m", title="localization error")
    ax.legend(fontsize=8)

    ax = axes[2]
    ax.plot(steps, np.cumsum(history["information_gain"]), color="tab:green",
            label="cumulative information gain (nats)")
    ax.set(xlabel="measurement", ylabel="nats", title="information gain and ESS")
    ax2 = ax.twinx()
    ax2.plot(steps, history["ess"], color="tab:purple", lw=0.8, alpha=0.7, label="ESS")
    ax2.set_ylabel("effective sample size")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [line.get_label() for line in lines], fontsize=8, loc="center right")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    return path


def plot_localization(path, *, bounds, runs: dict, track_policy: str, particles, weights,
                      truth, noise_std) -> Path:
    """The four-panel localization figure.

    Panels: (1) the domain with each agent's track and measurement locations
    (``track_policy``), the normalized posterior of the source location of agent 0 at the last
    step as shading (a kernel density with a bandwidth floor of 3 grid cells, so it shows
    at any concentration; contours at 10 % and 50 % of the peak), and the true source as a
    black X; (2) each agent's concentration history with the 1-sigma
    noise band (dashed); (3) the team's information gain per step (nats) for every policy;
    (4) the cumulative information gain, log scale.

    Args:
        path: PNG file to write.
        bounds: ``[[x_lo, x_hi], [y_lo, y_hi]]`` (m).
        runs: policy name -> run dict of ``experiments.localize.run_policy``.
        track_policy: the policy whose tracks and measurements panels 1-2 show.
        particles: ``[N, 3]`` final particles of agent 0 of ``track_policy``.
        weights: ``[N]`` their weights.
        truth: ``[2]`` true source position (m).
        noise_std: ``[T, A]`` sensor noise s.d. at each measurement.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bounds = np.asarray(bounds)
    run = runs[track_policy]
    fig, axes = new_figure(2, 2, figsize=(13, 10), constrained_layout=True)
    ax = axes[0, 0]
    dens, xc, yc = posterior_kde2d(particles[:, :2], weights, bounds)
    ax.pcolormesh(xc, yc, np.ma.masked_less_equal(dens, 1e-3), cmap="Blues", vmin=0, vmax=1,
                  shading="nearest", zorder=0)
    ax.contour(xc, yc, dens, levels=[0.1, 0.5], colors="navy", linewidths=1.0, zorder=3)
    pos = run["positions"]
    colors = _cmap("tab10")
    for a in range(pos.shape[1]):
        ax.plot(pos[:, a, 0], pos[:, a, 1], "-", color=colors(a), lw=1.0, label=f"agent {a}")
        ax.plot(pos[1:, a, 0], pos[1:, a, 1], ".", color=colors(a), ms=2.5)
        ax.plot(pos[0, a, 0], pos[0, a, 1], "o", color=colors(a), ms=5)
        ax.annotate(str(a), pos[-1, a], color=colors(a), fontsize=9, weight="bold")
    ax.plot(*truth, "x", color="crimson", ms=9, mew=1.5, label="true source", zorder=4)
    ax.set(xlim=bounds[0], ylim=bounds[1], aspect="equal", xlabel="x (m)", ylabel="y (m)",
           title=f"tracks and measurements ({track_policy}); blue: agent 0's final "
                 "posterior (normalized)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8, loc="lower left")

    ax = axes[0, 1]
    y = run["measurements"]
    steps = np.arange(1, y.shape[0] + 1)
    for a in range(y.shape[1]):
        ax.plot(steps, y[:, a], color=colors(a), lw=0.9, label=f"agent {a}")
        ax.plot(steps, y[:, a] + noise_std[:, a], "--", color=colors(a), lw=0.5)
        ax.plot(steps, y[:, a] - noise_std[:, a], "--", color=colors(a), lw=0.5)
    ax.set(xlabel="step", ylabel="concentration (g/m$^3$)",
           title="concentration history (dashed: 1$\\sigma$ noise band)")
    ax.legend(fontsize=8)

    styles = {"info": "tab:blue", "cost": "tab:orange", "random": "tab:green"}
    ax, ax_cum = axes[1, 0], axes[1, 1]
    for name, r in runs.items():
        gain = r["information_gain"].sum(axis=1)
        s = np.arange(1, gain.size + 1)
        ax.plot(s, gain, color=styles.get(name), lw=0.9, label=name)
        ax_cum.semilogy(s, np.maximum(np.cumsum(gain), 1e-6), color=styles.get(name), label=name)
    ax.set(xlabel="step", ylabel="D$_{KL}$ per step (nats, team sum)",
           title="information gain per step")
    ax.legend()
    ax_cum.set(xlabel="step", ylabel="cumulative information gain (nats)",
               title="cumulative information gain (log scale)")
    ax_cum.legend()
    fig.savefig(path, dpi=110)
    return path


def _seed_band(ax, steps, values, label: str) -> None:
    """The mean over seeds and its range (min to max), skipping NaN columns."""
    steps = np.asarray(steps, float)
    r = np.atleast_2d(np.asarray(values, float))
    ok = np.any(np.isfinite(r), axis=0)
    if not ok.any():
        return
    with np.errstate(all="ignore"):
        mean = np.nanmean(r[:, ok], axis=0)
        lo, hi = np.nanmin(r[:, ok], axis=0), np.nanmax(r[:, ok], axis=0)
    line, = ax.plot(steps[ok], mean, label=f"{label} (mean of {r.shape[0]} seeds)")
    ax.fill_between(steps[ok], lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)


def plot_learning_curves(path: str | Path, curves: dict, *, title: str = "",
                         ylabel: str = "mean per-agent episode return",
                         win_rates: dict | None = None) -> Path:
    """Learning curves: the mean over seeds and the range (min to max) over seeds.

    Args:
        path: PNG file to write.
        curves: ``{label: (steps[T], returns[S, T])}``; NaN entries (no episode ended in that
            interval) are skipped.
        title: figure title.
        ylabel: y-axis label.
        win_rates: ``{label: (steps[T], rates[S, T])}`` (SMAX: the share of episodes won),
            drawn in a second panel; ``None``: one panel.

    Returns:
        the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = new_figure(1, 2 if win_rates else 1, figsize=(11 if win_rates else 6, 4),
                           squeeze=False)
    ax = axes[0, 0]
    for label, (steps, returns) in curves.items():
        _seed_band(ax, steps, returns, label)
    ax.set_xlabel("environment steps (per seed)")
    ax.set_ylabel(ylabel)
    ax.set_title(title + ("\n" if title else "") + "band: min-max over seeds", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if win_rates:
        ax = axes[0, 1]
        for label, (steps, rates) in win_rates.items():
            _seed_band(ax, steps, rates, label)
        ax.set(xlabel="environment steps (per seed)", ylabel="win rate", ylim=(-0.02, 1.02))
        ax.set_title("share of the training episodes won in each chunk", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path
