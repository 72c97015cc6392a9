"""Metrics of the paper and the ``ovow bench`` runner.

>>> from ovow.bench import evaluate
>>> scores = evaluate(gt_scene, reconstructed_scene)      # dict: scene_iou_aabb, object_iou, pl, ...

- :mod:`ovow.bench.metrics`: :func:`evaluate` and the definition of every metric
- :mod:`ovow.bench.boxes`, :mod:`ovow.bench.shapes`, :mod:`ovow.bench.photometric`: the parts
- :mod:`ovow.bench.methods`: ``ovow``, ``gt-noise`` and ``hull-baseline``
- :mod:`ovow.bench.runner`: suites, resumable runs, tables, JSON and CSV
"""

from __future__ import annotations

from ovow.bench.metrics import METRICS, BenchError, MetricsConfig, evaluate, in_camera0
from ovow.bench.runner import SUITES, BenchConfig, run_bench

__all__ = ["METRICS", "SUITES", "BenchConfig", "BenchError", "MetricsConfig", "evaluate", "in_camera0", "run_bench"]
