"""Benchmarks (`exhil benchmark`, `python -m exhil.benchmarks.X`): figures printed, kept in the repo."""
