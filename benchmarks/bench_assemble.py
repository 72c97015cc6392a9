"""Assembly speed: milliseconds per frame for 5 moving objects of ~10k vertices (target <= 20 ms).

Usage::

    python benchmarks/bench_assemble.py [--frames 108] [--runs 5]

Every object is a rigid mover (the worst case: static objects are settled once, movers
every frame), one of them stacked on another, each trajectory with millimetre noise.
Prints the median over runs of the per-frame contact time (``ground="scene"``, the
world already aligned) and of the whole assembly with the RANSAC ground search.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import trimesh

from ovow.physics.assemble import assemble
from ovow.scene import Camera, Instance, Mesh, Motion, Scene, make_pose
from ovow.synth.toy import look_at


def _meshes() -> list[trimesh.Trimesh]:
    """Two ellipsoids and three boxes, each with the 10,242 vertices of a level-5 icosphere."""
    sphere = trimesh.creation.icosphere(subdivisions=5)
    out = [sphere.copy().apply_scale([0.06, 0.05, 0.04]), sphere.copy().apply_scale(0.05)]
    for half in ((0.1, 0.1, 0.03), (0.04, 0.04, 0.04), (0.06, 0.05, 0.05)):
        # a sphere clipped to a box: flat faces (for stacking), the sphere's vertex count
        out.append(trimesh.Trimesh(np.clip(sphere.vertices * 1.5 * np.array(half), -np.array(half), half), sphere.faces, process=False))
    return out


def scene(n_frames: int, seed: int = 0) -> Scene:
    """Five ~10k-vertex movers on the ground (one on another), sliding with noisy heights."""
    rng = np.random.default_rng(seed)
    meshes = _meshes()
    xy = [(-0.3, 0.2), (0.3, 0.25), (0.0, 0.0), (0.02, 0.01), (-0.3, -0.25)]
    instances = []
    for i, (mesh, (x, y)) in enumerate(zip(meshes, xy)):
        base = -mesh.vertices[:, 2].min() + (0.06 if i == 3 else 0.0)  # object 3 sits on box 2
        poses = np.stack([
            make_pose(t=[x + 0.002 * t, y, base + rng.normal(0, 0.002)]) for t in range(n_frames)
        ])
        instances.append(Instance(f"object_{i}", Motion.RIGID, Mesh(mesh.vertices, mesh.faces), poses))
    K = np.array([[400.0, 0, 255.5], [0, 400.0, 255.5], [0, 0, 1]])
    camera = Camera.static(K, n_frames, 512, 512, world_to_camera=look_at([0.0, -1.0, 0.8], [0.0, 0.0, 0.0]))
    return Scene(tuple(instances), camera)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=108)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args(argv)
    sc = scene(args.frames)
    print(f"{len(sc.instances)} movers, {[len(i.mesh.vertices) for i in sc.instances]} vertices, {sc.n_frames} frames")
    assemble(sc, ground="scene")  # warm-up: imports, first KD-trees
    contact, total = [], []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        assemble(sc, ground="scene")
        contact.append((time.perf_counter() - t0) / sc.n_frames * 1000)
        t0 = time.perf_counter()
        assemble(sc)
        total.append((time.perf_counter() - t0) / sc.n_frames * 1000)
    print(f"contact + support per frame: median {statistics.median(contact):.1f} ms (runs: "
          + ", ".join(f"{x:.1f}" for x in contact) + ")")
    print(f"whole assembly incl. ground RANSAC, per frame: median {statistics.median(total):.1f} ms (runs: "
          + ", ".join(f"{x:.1f}" for x in total) + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
