"""Benchmarks of speed and quality; each module runs as ``python -m benchmarks.<name>`` from the repository root
and writes its section of the experiments' history (``docs/experiments/``); :mod:`benchmarks.report` renders the
report's tables (BENCHMARKS.md) from their stored results."""
