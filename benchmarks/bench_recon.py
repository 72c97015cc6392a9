"""Reconstruction speed and memory: seconds per frame and peak RSS, per stage (issue 6 target).

Target: 108 frames of 512 x 512 RGB-D with 3-5 objects, <= 0.25 s per frame end to end on
2 CPU cores, peak RSS <= 3 GB.

    python benchmarks/bench_recon.py                       # 2 scenes x 3 runs, masks given and not
    python benchmarks/bench_recon.py --scenes 1 --runs 1 --frames 108 --size 512

Scenes come from ``ovow.synth.generate`` (seeded) into a temporary folder. Every run is a
fresh process (so peak RSS is that run's alone) with the recon cache off. Prints the
median over runs of each stage's seconds, the total, seconds per frame and peak RSS. The
per-object stages (mesh, track, motion, deform) are summed over objects, which the pipeline
builds ``ReconConfig.workers`` at a time: they can add up to more than the wall-clock total.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, resource, sys
import ovow
from ovow.io.sequence import open_sequence
path, use_masks = sys.argv[1], sys.argv[2] == "masks"
seq = open_sequence(path)
if not use_masks:
    from ovow.io.sequence import ArraySequence
    import numpy as np
    frames = list(seq)
    seq = ArraySequence(np.array([f.color for f in frames]), np.array([f.depth for f in frames]), K=seq.K, fps=seq.fps)
    del frames
scene = ovow.reconstruct(seq, cache=False)
recon = scene.meta["recon"]
print(json.dumps({"timings": dict(recon["timings"]), "n_frames": scene.n_frames, "objects": len(scene.instances),
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def run_once(path: Path, masks: bool) -> dict:
    env = dict(os.environ, OVOW_CACHE="0", OVOW_PROGRESS="0")
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), "masks" if masks else "none"],
                         capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2, help="generated scenes (seeds 0..N-1)")
    parser.add_argument("--runs", type=int, default=3, help="runs per scene and mask setting (median reported)")
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--motion", default="rigid", choices=["static", "rigid"])
    parser.add_argument("--no-masks-only", action="store_true", help="skip the given-masks runs")
    args = parser.parse_args()

    from ovow.synth import SynthConfig, generate

    with tempfile.TemporaryDirectory(prefix="bench_recon_") as tmp:
        for seed in range(args.scenes):
            path = generate(Path(tmp) / f"scene{seed}",
                            SynthConfig(seed=seed, motion=args.motion, n_frames=args.frames, size=args.size))
            for masks in ([False] if args.no_masks_only else [True, False]):
                results = [run_once(path, masks) for _ in range(args.runs)]
                stages = sorted({k for r in results for k in r["timings"]}, key=lambda k: (k == "total", k))
                med = {k: statistics.median(r["timings"].get(k, 0.0) for r in results) for k in stages}
                rss = max(r["rss_mb"] for r in results)
                n = results[0]["n_frames"]
                print(f"scene seed {seed}, {n} frames {args.size}x{args.size}, masks {'given' if masks else 'none'}, "
                      f"{results[0]['objects']} objects, median of {args.runs} run(s):")
                for k in stages:
                    print(f"  {k:<10} {med[k]:8.2f} s")
                print(f"  -> {med['total'] / n:.3f} s/frame, peak RSS {rss:.0f} MB")


if __name__ == "__main__":
    main()
