"""Segmentation alone (no given masks) against the ground-truth masks of generated scenes.

    python benchmarks/bench_segment.py --seeds 0:10 --out /tmp/bench_segment

Per scene of the ``4d`` suite (generated into ``OUT/data`` when missing): the number of
objects found against the true count, and for each true object the IoU over all frames
of the best-matching instance. This is the segmentation stage's share of the gap between
``ovow bench --masks gt`` and ``--masks none``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import ovow
from ovow.bench.methods import without_masks
from ovow.bench.runner import BenchConfig, _generate, scene_jobs
from ovow.recon.backends import default_backends, get_backend
from ovow.recon.pipeline import ReconConfig, _camera_stage, _load
from ovow.recon.segment import decompose


def score(path) -> tuple[int, int, list[float], float]:
    """(true count, found count, best IoU per true object, seconds of segmentation)."""
    full = ovow.open_sequence(path)
    truth = np.stack([full[t].mask for t in range(len(full))])
    seq, _ = _load(without_masks(full), None)
    config = ReconConfig()
    camera = _camera_stage(get_backend("camera", default_backends()["camera"]).load(), seq, None, config).camera
    start = time.perf_counter()
    tracks = decompose(seq, camera, config.segment).tracks
    seconds = time.perf_counter() - start
    ids = [i for i in np.unique(truth) if i]
    best = [max(((tr.masks & (truth == i)).sum() / max((tr.masks | (truth == i)).sum(), 1) for tr in tracks), default=0.0)
            for i in ids]
    return len(ids), len(tracks), best, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:10", help="A:B, scene seeds of the 4d suite")
    parser.add_argument("--out", default="bench_segment_out")
    args = parser.parse_args(argv)
    a, b = (int(x) for x in args.seeds.split(":"))
    exact, ious = 0, []
    for job in scene_jobs(BenchConfig(suite="4d", seeds=tuple(range(a, b)), out=args.out)):
        path = job.path if (job.path / "meta.json").exists() else _generate(job)
        n_true, n_found, best, seconds = score(path)
        exact += n_true == n_found
        ious += best
        print(f"seed {job.seed:3d}: {n_found} found / {n_true} true, best IoU per object "
              f"{' '.join(f'{x:.2f}' for x in best)} ({seconds:.1f} s)", flush=True)
    print(f"exact count in {exact} of {b - a} scenes; mean best IoU {np.mean(ious):.3f} over {len(ious)} objects; "
          f"share above 0.5: {np.mean(np.array(ious) > 0.5):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
