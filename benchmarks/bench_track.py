"""Tracking benchmark: milliseconds per frame and pose error of every object on generated scenes.

Ground-truth masks, camera and ground; the mesh comes from the mesh stage (as in the pipeline).

    python benchmarks/bench_track.py [--size 512] [--frames 108] [--seeds 3 5] [--repeat 3] [--out DIR]

Per object: median ms/frame over ``--repeat`` runs; median translation error (mm) of the object
frame and median rotation error (deg, since the anchor) over frames; the mean rotation error
since frame 0, as ``ovow bench`` scores it (``rot_err_deg``); rotation left out for objects with
a continuous rotational symmetry (``ovow.surfaces.symmetry_axis``), which get the mean error
of where their symmetry axis points instead (observable, unlike the spin about it).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from bench_mesh import objects, parse_args


def angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angles (deg) of rotations (T, 3, 3)."""
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def main() -> None:
    args = parse_args(__doc__, [3, 5])
    from ovow.recon.mesh import reconstruct_mesh
    from ovow.recon.track import track_instance
    from ovow.scene import invert_se3
    from ovow.surfaces import symmetry_axis

    rows = []
    for seed, seq, gt, inst, masks, anchor in objects(args, "ovow_bench_track_"):
        mesh, pose = reconstruct_mesh(seq, gt.camera, masks, anchor, support=gt.ground)
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            result = track_instance(seq, gt.camera, masks, mesh, anchor, pose)
            times.append((time.perf_counter() - t0) / len(seq))
        # the reconstructed object frame sits at a fixed offset from the true one
        expected = inst.poses @ (invert_se3(inst.poses[anchor]) @ pose)
        t_err = np.linalg.norm(result.poses[:, :3, 3] - expected[:, :3, 3], axis=1)
        R = np.einsum("tji,tjk->tik", result.poses[:, :3, :3], expected[:, :3, :3])
        r_err = angle(R)
        # since frame 0, as ovow.bench.metrics scores it: R_pred(t) R_pred(0)^T against the truth's
        turn = result.poses[:, :3, :3] @ result.poses[0, :3, :3].T
        true_turn = expected[:, :3, :3] @ expected[0, :3, :3].T
        r0_err = angle(turn @ np.swapaxes(true_turn, 1, 2))
        axis = symmetry_axis(inst.mesh.vertices, inst.mesh.faces)
        symmetric = axis is not None
        note = ""
        if symmetric:
            a0 = inst.poses[0, :3, :3] @ axis
            cos = np.abs(np.einsum("ti,ti->t", turn @ a0, true_turn @ a0))
            note = f" (symmetric: axis {np.degrees(np.arccos(np.clip(cos, -1, 1))).mean():5.2f} deg)"
        rows.append((statistics.median(times), str(inst.motion), np.median(t_err), np.median(r_err), symmetric,
                     r0_err.mean()))
        print(f"seed {seed} {inst.label:12s} {inst.motion!s:7s} {rows[-1][0] * 1000:6.1f} ms/frame  "
              f"t_err {np.median(t_err) * 1000:5.2f} mm  r_err {np.median(r_err):6.2f} deg  "
              f"since frame 0 {r0_err.mean():6.2f} deg{note}  reregistered {len(result.reregistered)}", flush=True)
    ms = np.array([r[0] for r in rows]) * 1000
    rigid = [r for r in rows if r[1] == "rigid"]
    print(f"\n{len(rows)} objects ({args.size} px, {args.frames} frames): median {np.median(ms):.1f} ms/frame/object, "
          f"mean {ms.mean():.1f}")
    if rigid:
        print(f"rigid movers: median t_err {np.median([r[2] for r in rigid]) * 1000:.2f} mm, median r_err "
              f"{np.median([r[3] for r in rigid if not r[4]] or [np.nan]):.2f} deg, mean since frame 0 "
              f"{np.mean([r[5] for r in rigid if not r[4]] or [np.nan]):.2f} deg (non-symmetric)")


if __name__ == "__main__":
    main()
