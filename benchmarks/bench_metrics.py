"""Target: all metrics of one benchmark scene in <= 2 s (issue 3, "Performance").

Scenes are composed by ``ovow.synth.compose`` at the paper's size (108 frames, 512 x 512,
5 objects; no rendering needed), the prediction is the ``gt-noise`` method, and PL renders
the ground truth as its target (no input video), which costs about what reading the video
frames would. Prints the median of several runs per motion kind.

    python benchmarks/bench_metrics.py [--runs 5] [--frames 108] [--size 512] [--objects 5]
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--objects", type=int, default=5)
    parser.add_argument("--motions", default="static,rigid,deformable")
    args = parser.parse_args()

    from ovow.bench.methods import gt_noise
    from ovow.bench.metrics import evaluate
    from ovow.synth import SynthConfig, compose

    for motion in args.motions.split(","):
        gt = compose(SynthConfig(seed=0, motion=motion, n_frames=args.frames, size=args.size, n_objects=args.objects))
        pred = gt_noise(gt, seed=1)
        # the per-object rows too (``objects=``), as ``ovow bench`` asks for them, with each true surface's seen share
        evaluate(gt, pred, objects=[])  # warm-up: imports (open3d, trimesh, scipy) are not the metric's cost
        times, cpu = [], []
        for _ in range(args.runs):
            start, start_cpu = time.perf_counter(), time.process_time()
            evaluate(gt, pred, objects=[])
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
        # CPU time too: on a shared machine wall time mostly measures the other jobs
        print(
            f"{motion:10s} {len(gt.instances)} objects, {gt.n_frames} frames, {args.size}px: "
            f"median {statistics.median(times):.2f} s wall (min {min(times):.2f}, max {max(times):.2f}), "
            f"{statistics.median(cpu):.2f} s CPU, {args.runs} runs"
        )


if __name__ == "__main__":
    main()
