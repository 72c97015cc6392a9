"""Synthetic scenes with exact ground truth, rendered with MuJoCo (benchmarks, tests, data)."""
