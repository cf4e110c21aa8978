"""infomarl: information-driven multi-agent sensing and coordination in JAX."""

__version__ = "0.1.0"

__all__ = ["__version__"]
