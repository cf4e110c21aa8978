"""One sensor sweeps a domain downwind of a release while a particle filter localizes it."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from infomarl._validation import check_out_dir, check_positive_int
from infomarl.inference import particle_filter
from infomarl.plumes import SourceParams
from infomarl.plumes.scenarios import default_scenario

__all__ = ["DemoConfig", "default_scenario", "lawnmower", "run_demo"]


@dataclass(frozen=True)
class DemoConfig:
    """Settings of ``infomarl demo``, validated on construction.

    Attributes:
        seed: PRNG seed of the measurement noise and the filter.
        num_particles: particles of the filter.
        num_steps: measurements along the sweep.
        source: true source ``(x m, y m, log_rate)``, inside the scenario's domain.
        out: output folder (PNG and JSON; must not be an existing file).
        progress: show a progress bar.

    Raises:
        ValueError: a count that is not positive, a source outside the domain or not three
            finite numbers, or ``out`` an existing file.
        TypeError: a count that is not an integer.
    """

    seed: int = 0
    num_particles: int = 4000
    num_steps: int = 200
    source: tuple[float, float, float] = (30.0, 55.0, 0.5)
    out: str = "results"
    progress: bool = True

    def __post_init__(self):
        check_positive_int("num_particles", self.num_particles)
        check_positive_int("num_steps", self.num_steps)
        source = tuple(float(v) for v in self.source)
        if len(source) != 3 or not np.all(np.isfinite(source)):
            raise ValueError(f"`source` must be three finite numbers (x m, y m, log_rate), got "
                             f"{self.source!r}")
        object.__setattr__(self, "source", source)
        (x_lo, x_hi), (y_lo, y_hi) = np.asarray(default_scenario().prior.bounds, float)
        if not (x_lo < source[0] < x_hi and y_lo < source[1] < y_hi):
            raise ValueError(f"`source` X Y = ({source[0]:g}, {source[1]:g}) must lie inside the "
                             f"domain [{x_lo:g}, {x_hi:g}] m x [{y_lo:g}, {y_hi:g}] m")
        check_out_dir("out", self.out)


def lawnmower(num_steps: int, bounds=((0.0, 100.0), (0.0, 100.0)),
              num_legs: int = 10) -> np.ndarray:
    """A boustrophedon sweep of ``num_steps`` positions ``[T, 2]`` (m): legs along y.

    Legs are evenly spaced in x across the domain, alternating direction.
    """
    (x_lo, x_hi), (y_lo, y_hi) = bounds
    per_leg = int(np.ceil(num_steps / num_legs))
    xs = np.linspace(x_lo, x_hi, num_legs + 2)[1:-1]
    ys = np.linspace(y_lo, y_hi, per_leg + 2)[1:-1]
    legs = [np.stack([np.full(per_leg, x), ys if i % 2 == 0 else ys[::-1]], -1)
            for i, x in enumerate(xs)]
    return np.concatenate(legs)[:num_steps]


def run_demo(config: DemoConfig = DemoConfig()) -> dict:
    """Simulate a release, run the filter along a sweep, write ``demo.png``/``demo.json``.

    Returns:
        The summary dictionary written to ``demo.json``.
    """
    from infomarl.plotting import plot_filter_run  # matplotlib only when plotting

    scenario = default_scenario()
    truth = SourceParams(*(jnp.asarray(v, jnp.float32) for v in config.source))
    track = jnp.asarray(lawnmower(config.num_steps), jnp.float32)
    key = jax.random.key(config.seed)
    key_noise, key_init, key_filter = jax.random.split(key, 3)
    values = scenario.simulate(key_noise, truth, track)

    state = particle_filter.init(key_init, scenario, config.num_particles,
                                 capacity=config.num_steps)
    history = {"error": [], "sd": [], "information_gain": [], "ess": []}
    start = time.perf_counter()
    keys = jax.random.split(key_filter, config.num_steps)
    for t in tqdm(range(config.num_steps), desc="filtering", disable=not config.progress):
        state, info = particle_filter.update(keys[t], state, scenario, track[t], values[t])
        mean = state.belief.mean()
        history["error"].append(float(jnp.linalg.norm(mean[:2] - truth.stack()[:2])))
        history["sd"].append(float(jnp.sqrt(jnp.trace(state.belief.cov()[:2, :2]))))
        history["information_gain"].append(float(info.information_gain))
        history["ess"].append(float(info.ess))
    elapsed = time.perf_counter() - start
    history = {k: np.asarray(v) for k, v in history.items()}

    belief = state.belief
    mean, sd = np.asarray(belief.mean()), np.asarray(belief.std())
    out = check_out_dir("out", config.out, create=True)
    gx, gy = np.meshgrid(np.linspace(0, 100, 201), np.linspace(0, 100, 201))
    field = np.asarray(scenario.mean(truth, jnp.stack([gx, gy], -1)))
    png = plot_filter_run(
        out / "demo.png", bounds=np.asarray(scenario.prior.bounds), field=(gx, gy, field),
        track=np.asarray(track), values=np.asarray(values), particles=np.asarray(belief.array()),
        weights=np.asarray(belief.weights()), truth=np.asarray(truth.stack()), history=history,
        title=f"infomarl demo: one sensor, {config.num_steps} measurements, "
              f"{config.num_particles} particles",
    )
    below = np.nonzero(history["error"] < 5.0)[0]
    summary = {
        "config": asdict(config),
        "truth": dict(zip(("x", "y", "log_rate"), map(float, config.source), strict=True)),
        "posterior_mean": dict(zip(("x", "y", "log_rate"), map(float, mean), strict=True)),
        "posterior_sd": dict(zip(("x", "y", "log_rate"), map(float, sd), strict=True)),
        "final_error_m": float(history["error"][-1]),
        "first_step_within_5m": int(below[0]) + 1 if below.size else None,
        "cumulative_information_gain_nats": float(history["information_gain"].sum()),
        "log_evidence": float(state.log_evidence),
        "seconds": elapsed,
        "figure": str(png),
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2))
    return summary
