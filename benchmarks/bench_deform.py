"""Deformable tracking speed (issue 7 target: <= 0.5 s per frame for a 5k-vertex template on 2 cores).

A ball template of ~5k vertices is squashed and slid over ``--frames`` frames, rendered to
depth by Open3D ray casting at 256 x 256, and tracked with :func:`ovow.recon.deform.track_deformable`
from frame 0. Prints the median seconds per tracked frame over ``--runs`` runs and the
median per-vertex error against the ground truth; also the CPU seconds per frame, which the
load of a shared machine does not change.

    python benchmarks/bench_deform.py [--frames 12] [--runs 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

SIZE = 256


def _sequence(n_frames: int):
    import open3d as o3d
    import trimesh

    from ovow.io.sequence import ArraySequence
    from ovow.scene import Camera
    from ovow.synth.toy import look_at

    ball = trimesh.creation.uv_sphere(radius=0.06, count=[50, 50])  # ~5k vertices
    ball = trimesh.Trimesh(ball.vertices, ball.faces)  # merged seam: watertight
    gt = []
    for t in range(n_frames):
        s = 0.5 - 0.5 * np.cos(2 * np.pi * t / max(n_frames - 1, 1))
        v = ball.vertices.copy()
        v[:, 2] *= 1 - 0.35 * s
        v[:, :2] *= 1 + 0.18 * s
        v[:, 2] -= v[:, 2].min()
        v[:, 0] += 0.004 * t
        gt.append(v)
    gt = np.array(gt)
    f = SIZE * 1.1
    K = np.array([[f, 0, (SIZE - 1) / 2], [0, f, (SIZE - 1) / 2], [0, 0, 1.0]])
    E = look_at([0.05, -0.35, 0.3], [0.03, 0, 0.04])
    depths, masks = [], []
    for v in gt:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(ball.faces.astype(np.uint32)))
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), SIZE, SIZE)
        t_hit = scene.cast_rays(rays)["t_hit"].numpy()
        z = t_hit * (rays.numpy()[..., 3:] @ E[:3, :3].T)[..., 2]
        hit = np.isfinite(t_hit)
        depths.append(np.where(hit, z, 0.0).astype(np.float32))
        masks.append(hit)
    seq = ArraySequence(np.zeros((n_frames, SIZE, SIZE, 3), np.uint8), np.array(depths), K=K)
    return seq, Camera.static(K, n_frames, SIZE, SIZE, world_to_camera=E), np.array(masks), gt, np.asarray(ball.faces)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the target is 2 cores)")
    args = parser.parse_args()
    import torch

    from ovow.recon.deform import track_deformable
    from ovow.scene import Ground, Mesh, make_pose

    torch.set_num_threads(args.threads)
    seq, camera, masks, gt, faces = _sequence(args.frames)
    centre = gt[0].mean(axis=0)
    template = Mesh(gt[0] - centre, faces)
    times, cpu, errors = [], [], []
    for _ in range(args.runs):
        t0, c0 = time.perf_counter(), time.process_time()
        res = track_deformable(seq, camera, masks, template, 0, make_pose(t=centre), support=Ground())
        times.append((time.perf_counter() - t0) / (args.frames - 1))
        cpu.append((time.process_time() - c0) / (args.frames - 1))
        world = np.einsum("tij,tvj->tvi", res.poses[:, :3, :3], res.vertices) + res.poses[:, None, :3, 3]
        errors.append(float(np.median(np.linalg.norm(world - gt, axis=2))))
    print(f"template: {len(template.vertices)} vertices, {args.frames} frames at {SIZE}x{SIZE}, "
          f"{args.threads} torch thread(s), {args.runs} runs")
    print(f"seconds per frame: median {np.median(times):.3f} (runs: {', '.join(f'{t:.3f}' for t in times)})")
    # CPU seconds do not depend on what else runs on the machine: on a single thread they are the
    # seconds per frame on an idle core (the tracker runs torch single-threaded)
    print(f"CPU seconds per frame: median {np.median(cpu):.3f} (runs: {', '.join(f'{t:.3f}' for t in cpu)}); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"per-vertex error: median {np.median(errors) * 100:.2f} cm")


if __name__ == "__main__":
    main()
