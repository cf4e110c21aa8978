"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import json
import platform
import time

import jax
import numpy as np


def timeit(fn, *args, repeat: int = 10, warmup: int = 2) -> dict:
    """Median and spread of wall time (s) of ``fn(*args)`` after compilation."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    t = np.asarray(times)
    return {"median_s": float(np.median(t)), "min_s": float(t.min()), "max_s": float(t.max()),
            "repeat": repeat}


def machine() -> dict:
    """What the figures were measured on."""
    import os

    return {"backend": jax.default_backend(), "devices": len(jax.devices()),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__}


def emit(name: str, figures: dict) -> None:
    """Print one JSON line ``{"benchmark": name, ...figures, "machine": ...}``."""
    print(json.dumps({"benchmark": name, **figures, "machine": machine()}), flush=True)
