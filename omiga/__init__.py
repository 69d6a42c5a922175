"""omiga: offline cooperative multi-agent reinforcement learning (OMIGA and baselines) in JAX."""

__version__ = "0.1.0"
