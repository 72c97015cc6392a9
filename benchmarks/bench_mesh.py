"""Mesh stage benchmark: time per object and quality against ground truth on generated RGB-D scenes.

Uses the ground-truth masks, camera and ground of each scene, so it measures the mesh stage
alone (segmentation and camera errors are the pipeline benchmark's business).

    python benchmarks/bench_mesh.py [--size 512] [--frames 108] [--seeds 0 1 2] [--repeat 3] [--out DIR]

Prints, per object: median seconds over ``--repeat`` runs, volumetric IoU, symmetric mean
surface distance (mm), Chamfer-L2 (cm^2, the mean of the two directions' mean squared distances,
as ``ovow bench`` reports it: a few large errors dominate it) and F-score at 1 cm, at the anchor
frame; then means over objects and per shape.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

#: scene recipes cycled over the seeds: layouts and cameras of the paper's benchmark
RECIPES = [
    dict(layout="spread", motion="static", camera="static"),
    dict(layout="touching", motion="static", camera="static"),
    dict(layout="stacked", motion="static", camera="static"),
    dict(layout="spread", motion="rigid", camera="static"),
    dict(layout="clutter", motion="static", camera="arc"),
    dict(layout="spread", motion="rigid", camera="arc"),
]


def scene_dir(root: Path, seed: int, size: int, frames: int) -> Path:
    """Generate (once) the scene of ``seed`` under ``root``."""
    from ovow.synth import SynthConfig, generate

    recipe = RECIPES[seed % len(RECIPES)]
    out = root / f"seed{seed}_{size}_{frames}"
    if not out.exists():
        generate(out, SynthConfig(seed=seed, size=size, n_frames=frames, **recipe))
    return out


def compare(mesh, pose, gt_mesh, gt_pose) -> tuple[float, float, float, float]:
    """(IoU, mean surface distance m, F-score at 1 cm, Chamfer-L2 m^2) of two posed meshes."""
    import manifold3d
    from scipy.spatial import cKDTree

    from ovow.recon.geometry import sample_surface, transform

    def solid(m, p):
        return manifold3d.Manifold(manifold3d.Mesh(transform(m.vertices, p).astype(np.float32),
                                                   m.faces.astype(np.uint32)))

    a, b = solid(mesh, pose), solid(gt_mesh, gt_pose)
    iou = (a ^ b).volume() / (a + b).volume()
    pa = transform(sample_surface(mesh, 5000)[0], pose)
    pb = transform(sample_surface(gt_mesh, 5000)[0], gt_pose)
    d_ab, d_ba = cKDTree(pb).query(pa)[0], cKDTree(pa).query(pb)[0]
    precision, recall = (d_ab < 0.01).mean(), (d_ba < 0.01).mean()
    f = 2 * precision * recall / max(precision + recall, 1e-12)
    chamfer = 0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2))
    return float(iou), float(0.5 * (d_ab.mean() + d_ba.mean())), float(f), float(chamfer)


def parse_args(doc: str, seeds: list[int]) -> argparse.Namespace:
    """Command line shared by the stage benchmarks (``doc``: the script's docstring)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--seeds", type=int, nargs="+", default=seeds)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="where scenes are generated (default: a temp dir)")
    return parser.parse_args()


def objects(args: argparse.Namespace, prefix: str) -> Iterator[tuple]:
    """Yield ``(seed, seq, gt, inst, masks, anchor)`` for every object the pipeline keeps.

    ``masks`` (T, H, W) bool are the ground-truth masks of ``inst``; ``anchor`` its largest-mask frame.
    """
    import ovow
    from ovow.io.sequence import open_sequence

    root = args.out or Path(tempfile.mkdtemp(prefix=prefix))
    for seed in args.seeds:
        d = scene_dir(root, seed, args.size, args.frames)
        seq = open_sequence(d)
        gt = ovow.load(d / "gt")
        ids = np.stack([f.mask for f in seq])
        for k, inst in enumerate(gt.instances):
            masks = ids == k + 1
            areas = masks.sum(axis=(1, 2))
            if areas.max() < 200:  # tau_area: the pipeline drops these
                continue
            yield seed, seq, gt, inst, masks, int(np.argmax(areas))


def main() -> None:
    args = parse_args(__doc__, [0, 1, 2, 3, 4, 5])
    from ovow.recon.mesh import reconstruct_mesh

    rows, shapes = [], {}
    for seed, seq, gt, inst, masks, anchor in objects(args, "ovow_bench_mesh_"):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            mesh, pose = reconstruct_mesh(seq, gt.camera, masks, anchor, support=gt.ground)
            times.append(time.perf_counter() - t0)
        iou, dist, f, chamfer = compare(mesh, pose, inst.mesh, inst.poses[anchor])
        rows.append((statistics.median(times), iou, dist, f, chamfer * 1e4, mesh.watertight))
        shapes.setdefault(inst.label.rsplit("_", 1)[0], []).append(iou)
        print(f"seed {seed} {RECIPES[seed % len(RECIPES)]['layout']:9s} {inst.label:12s} "
              f"{rows[-1][0]:6.2f} s  IoU {iou:.3f}  dist {dist * 1000:5.2f} mm  CD-L2 {chamfer * 1e4:6.3f}  F@1cm {f:.3f}  "
              f"V {len(mesh.vertices)}  watertight {mesh.watertight}", flush=True)
    t, iou, dist, f, cd, wt = (np.array(c, float) for c in zip(*rows))
    print(f"\n{len(rows)} objects ({args.size} px, {args.frames} frames): median {np.median(t):.2f} s/object, "
          f"total {t.sum():.1f} s; mean IoU {iou.mean():.3f}, mean dist {dist.mean() * 1000:.2f} mm, "
          f"mean CD-L2 {cd.mean():.3f} cm^2, mean F@1cm {f.mean():.3f}, watertight {wt.mean() * 100:.0f} %")
    print("mean IoU per shape: " + ", ".join(f"{k} {np.mean(v):.3f} ({len(v)})" for k, v in sorted(shapes.items())))


if __name__ == "__main__":
    main()
