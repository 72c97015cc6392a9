"""Verification speed: a 5-object rigid scene stepped for 2 s of simulated time (target >= 5x real time).

Usage::

    python benchmarks/bench_verify.py [--runs 5] [--collision default] [--seed 0]

The scene comes from :mod:`ovow.synth` (5 objects, rigid movers). The first run
decomposes the collision hulls (cached afterwards, as in normal use) and is not timed.
Prints the median over runs of the real-time factor of the stepping (simulated seconds
per wall second) and of the whole call (model build from the cached hulls included).
"""

from __future__ import annotations

import argparse
import statistics
import time

from ovow.physics.verify import verify
from ovow.synth.compose import compose
from ovow.synth.config import SynthConfig


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--collision", default="default")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    scene = compose(SynthConfig(seed=args.seed, motion="rigid", n_objects=5, n_frames=30, size=64))
    first = verify(scene, collision=args.collision)  # warm-up: hull decomposition into the cache
    print(f"{len(scene.instances)} objects ({', '.join(scene.labels)}), collision {args.collision!r}, "
          f"{first.steps} steps for {first.seconds:g} s, stable={first.stable}")
    stepping, whole = [], []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        report = verify(scene, collision=args.collision)
        whole.append(report.seconds / (time.perf_counter() - t0))
        stepping.append(report.realtime_factor)
    print(f"stepping: median {statistics.median(stepping):.1f}x real time (runs: "
          + ", ".join(f"{x:.1f}" for x in stepping) + ")")
    print(f"whole verify call: median {statistics.median(whole):.1f}x real time (runs: "
          + ", ".join(f"{x:.1f}" for x in whole) + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
