"""Benchmark: USD export of 108 frames x 20k deforming vertices (target <= 2 s for ``scene.usd``).

Times :func:`ovow.export.usd.to_usd` with precomputed collision hulls (the decomposition
is cached in real use and benchmarked with the collision module), for the binary crate
(``scene.usd``) and the text format (``scene.usda``), and prints the median of several runs.

    python benchmarks/bench_usd.py [--runs 5] [--frames 108] [--vertices 20000]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def deforming_scene(n_frames: int, n_vertices: int, seed: int = 0):
    """One deformable UV sphere with about ``n_vertices`` vertices, breathing and sliding over ``n_frames``."""
    import trimesh

    from ovow.scene import Camera, Instance, Mesh, Scene, make_pose
    from ovow.synth.toy import look_at

    count = round(np.sqrt(n_vertices / 4.0))  # a [c, 2c] UV sphere has about 4 c^2 vertices
    sphere = trimesh.creation.uv_sphere(radius=0.1, count=[count, 2 * count])
    rng = np.random.default_rng(seed)
    colours = np.concatenate(
        [rng.integers(0, 256, (len(sphere.vertices), 3)), np.full((len(sphere.vertices), 1), 255)], 1
    )
    mesh = Mesh(sphere.vertices, sphere.faces, vertex_colors=colours)
    phase = np.linspace(0.0, 2.0 * np.pi, n_frames)
    scale = 1.0 + 0.2 * np.sin(phase)[:, None, None] * np.array([1.0, 1.0, -1.0])
    vertices = mesh.vertices[None] * scale
    poses = np.stack([make_pose(t=[0.2 * np.sin(p), 0.0, 0.1]) for p in phase])
    inst = Instance("blob_0", "deformable", mesh, poses, vertices=vertices)
    K = np.array([[600.0, 0, 255.5], [0, 600.0, 255.5], [0, 0, 1]])
    camera = Camera.static(K, n_frames, 512, 512, world_to_camera=look_at([0, -1, 0.6], [0, 0, 0.1]))
    return Scene((inst,), camera, fps=30.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--vertices", type=int, default=20000)
    args = parser.parse_args()

    from ovow.export.collision import scene_hulls
    from ovow.export.usd import to_usd

    scene = deforming_scene(args.frames, args.vertices)
    n_vertices = len(scene.instances[0].mesh.vertices)
    hulls = scene_hulls(scene, "hull", cache_dir=False)
    print(f"scene: {args.frames} frames x {n_vertices} deforming vertices, {args.runs} runs each")
    with tempfile.TemporaryDirectory() as tmp:
        for filename in ("scene.usd", "scene.usda"):
            times = []
            for run in range(args.runs):
                out = Path(tmp) / f"{filename}-{run}"
                start = time.perf_counter()
                path = to_usd(scene, out, hulls=hulls, filename=filename)
                times.append(time.perf_counter() - start)
            size = path.stat().st_size / 1e6
            print(
                f"{filename:11s} median {statistics.median(times):.3f} s "
                f"(min {min(times):.3f}, max {max(times):.3f}), {size:.1f} MB"
            )


if __name__ == "__main__":
    main()
