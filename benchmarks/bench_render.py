"""Target: render a 108-frame 512 x 512 synthetic scene (RGB + depth + segmentation) in <= 15 s on 2 cores.

Usage: python benchmarks/bench_render.py [--runs 3] [--frames 108] [--size 512] [--motion rigid]

Prints the median over runs of: composing the scene (settling, paths), rendering only
(``render_frames``: the three passes per frame), and the full ``render`` call that also
encodes the PNGs and writes the ground-truth bundle. Shadows and multisampling are off
(the library default); ``--realistic`` turns both on to show what they cost.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--motion", default="rigid", choices=["static", "rigid", "deformable"])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--realistic", action="store_true", help="shadows and 4x multisampling on")
    args = parser.parse_args()

    from ovow.synth import SynthConfig, compose, render
    from ovow.synth.render import render_frames

    config = SynthConfig(seed=args.seed, motion=args.motion, n_frames=args.frames, size=args.size)
    flags = {"shadows": args.realistic, "multisample": args.realistic, "textures": config.textures}
    times: dict[str, list[float]] = {"compose": [], "render passes only": [], "render + write (total)": []}
    scene = None
    for _ in range(args.runs):
        t0 = time.perf_counter()
        scene = compose(config)
        times["compose"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _frame in render_frames(scene, **flags):
            pass
        times["render passes only"].append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            render(scene, Path(tmp) / "seq", **flags)
            times["render + write (total)"].append(time.perf_counter() - t0)
    n = len(scene.instances)
    print(f"{args.frames} frames {args.size}x{args.size}, {args.motion}, {n} objects, shadows/multisample {args.realistic}, "
          f"median of {args.runs} runs:")
    for name, values in times.items():
        med = statistics.median(values)
        print(f"  {name:24s} {med:7.2f} s  ({1000 * med / args.frames:6.1f} ms/frame)  runs: {', '.join(f'{v:.2f}' for v in values)}")
    total = statistics.median(times["render + write (total)"])
    print(f"target <= 15 s for render + write: {'met' if total <= 15 else 'NOT met'} ({total:.2f} s)")


if __name__ == "__main__":
    main()
