"""Segmentation alone (no given masks) against the ground-truth masks of generated scenes.

    python benchmarks/bench_segment.py --seeds 0:10 --out /tmp/bench_segment

Per scene of the ``4d`` suite (generated into ``OUT/data`` when missing): the number of
objects found against the true count, and for each true object the IoU over all frames
of the best-matching instance. This is the segmentation stage's share of the gap between
``ovow bench --masks gt`` and ``--masks none``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import ovow
from ovow.bench.methods import without_masks
from ovow.bench.runner import BenchConfig, _generate, scene_jobs
from ovow.recon.backends import default_backends, get_backend
from ovow.recon.pipeline import ReconConfig, _camera_stage, _load
from ovow.recon.segment import SegmentConfig, decompose

#: a found instance holding this share of a true object's pixels has (a piece of) it
HOLDS = 0.2


def diagnose(truth: np.ndarray, tracks) -> list[str]:
    """What is wrong in one scene: ``merge a+b``, ``split a``, ``missing a``, ``fragment of a`` (true ids a, b),
    ``extra k`` (found instance k, on no true object)."""
    ids = [i for i in np.unique(truth) if i]
    true = {i: truth == i for i in ids}
    # share[k][i]: the part of true object i's pixels (all frames) found as instance k
    share = [{i: (tr.masks & true[i]).sum() / max(true[i].sum(), 1) for i in ids} for tr in tracks]
    # own[k]: the part of instance k's pixels on some true object
    own = [sum((tr.masks & true[i]).sum() for i in ids) / max(tr.masks.sum(), 1) for tr in tracks]
    out = []
    for k, sh in enumerate(share):
        held = [i for i in ids if sh[i] >= HOLDS]
        if len(held) > 1:
            out.append("merge " + "+".join(str(i) for i in held))
        elif not held and own[k] < 0.5:
            out.append(f"extra {k}")
        elif not held:  # mostly on a true object, too little of it to count as (a piece of) it
            out.append(f"fragment of {max(ids, key=lambda i: sh[i])}")
    for i in ids:
        pieces = sum(sh[i] >= HOLDS for sh in share)
        if pieces > 1:
            out.append(f"split {i}")
        elif pieces == 0 and max((sh[i] for sh in share), default=0.0) < 0.05:
            out.append(f"missing {i}")
    return out


def score(path, overrides: dict) -> tuple[int, int, list[float], float, list[str]]:
    """(true count, found count, best IoU per true object, seconds of segmentation, diagnosis)."""
    full = ovow.open_sequence(path)
    truth = np.stack([full[t].mask for t in range(len(full))])
    seq, _ = _load(without_masks(full), None)
    config = ReconConfig()
    camera = _camera_stage(get_backend("camera", default_backends()["camera"]).load(), seq, None, config).camera
    start = time.perf_counter()
    tracks = decompose(seq, camera, dataclasses.replace(config.segment, **overrides)).tracks
    seconds = time.perf_counter() - start
    ids = [i for i in np.unique(truth) if i]
    best = [max(((tr.masks & (truth == i)).sum() / max((tr.masks | (truth == i)).sum(), 1) for tr in tracks), default=0.0)
            for i in ids]
    return len(ids), len(tracks), best, seconds, diagnose(truth, tracks)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:10", help="A:B, scene seeds of the 4d suite")
    parser.add_argument("--out", default="bench_segment_out")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a SegmentConfig field (e.g. a rule switched off, for a before/after)")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        name, value = item.split("=", 1)
        overrides[name] = type(getattr(SegmentConfig(), name))(value)
    a, b = (int(x) for x in args.seeds.split(":"))
    exact, ious = 0, []
    for job in scene_jobs(BenchConfig(suite="4d", seeds=tuple(range(a, b)), out=args.out)):
        path = job.path if (job.path / "meta.json").exists() else _generate(job)
        n_true, n_found, best, seconds, wrong = score(path, overrides)
        exact += n_true == n_found
        ious += best
        print(f"seed {job.seed:3d}: {n_found} found / {n_true} true, best IoU per object "
              f"{' '.join(f'{x:.2f}' for x in best)} ({seconds:.1f} s) {', '.join(wrong) or 'ok'}", flush=True)
    print(f"exact count in {exact} of {b - a} scenes; mean best IoU {np.mean(ious):.3f} over {len(ious)} objects; "
          f"share above 0.5: {np.mean(np.array(ious) > 0.5):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
