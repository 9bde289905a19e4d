"""Benchmarks of cannula_jax against SciPy baselines: `python -m benchmarks --help`."""
