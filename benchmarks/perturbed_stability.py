"""Perturbed ground-truth scenes: unstable or invalid before ``assemble``, stable after it?

Each case composes a ground-truth scene with :mod:`ovow.synth` (seeded), applies one
perturbation, and runs :func:`ovow.physics.verify` before and after
:func:`ovow.physics.assemble` (no scene cloud: the objects' own points give the ground).
Perturbations, by case index modulo 4:

- ``lift``: one object raised 1-5 cm (every frame);
- ``sink``: one object lowered 1-3 cm into its support;
- ``tilt``: the whole world (objects and camera) tilted 5-10 deg about a horizontal axis
  through the scene centre, the ground left claiming z = 0 (an unaligned reconstruction);
- ``stack``: in a stacked layout, the top object moved 1-2 cm up or down against its base.

Usage::

    python benchmarks/perturbed_stability.py [--cases 50] [--collision hull] [--frames 30] [--json out.json]

A case succeeds when the perturbed scene is unstable or invalid and the assembled one is
stable. Prints each case and the success rate, and how many ground-truth scenes are stable
as generated and after assembly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from ovow.errors import OvowError
from ovow.physics.assemble import assemble, shift_z
from ovow.physics.verify import verify
from ovow.scene import Motion, Scene, invert_se3, make_pose
from ovow.synth.compose import compose
from ovow.synth.config import SynthConfig

KINDS = ("lift", "sink", "tilt", "stack")


def _tilted(scene: Scene, degrees: float, rng: np.random.Generator) -> Scene:
    from scipy.spatial.transform import Rotation

    heading = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(heading), np.sin(heading), 0.0])
    lo, hi = scene.bounds()
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    R = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
    T = make_pose(R, centre - R @ centre)
    instances = [dataclasses.replace(inst, poses=T @ inst.poses) for inst in scene.instances]
    camera = dataclasses.replace(scene.camera, world_to_camera=scene.camera.world_to_camera @ invert_se3(T))
    return dataclasses.replace(scene, instances=tuple(instances), camera=camera)


def perturbed_case(index: int, n_frames: int) -> tuple[Scene, Scene, dict]:
    """The ground-truth scene of case ``index``, its perturbed copy, and what was done to it."""
    rng = np.random.default_rng(1000 + index)
    kind = KINDS[index % 4]
    motion = "static" if (index // 4) % 2 == 0 else "rigid"
    layout = "stacked" if kind == "stack" else str(rng.choice(["spread", "touching", "stacked"]))
    for attempt in range(5):  # some seeds have no collision-free mover path: the next one is drawn
        try:
            seed = index + 1000 * attempt
            scene = compose(SynthConfig(seed=seed, motion=motion, layout=layout, n_frames=n_frames, size=64))
            break
        except OvowError:
            if attempt == 4:
                raise
    gt = scene
    candidates = [inst.label for inst in scene.instances if inst.motion != Motion.DEFORMABLE]
    info = {"case": index, "seed": seed, "kind": kind, "motion": motion, "layout": layout}
    if kind == "lift":
        label, dz = str(rng.choice(candidates)), float(rng.uniform(0.01, 0.05))
        scene, info["object"], info["dz_m"] = shift_z(scene, {label: dz}), label, dz
    elif kind == "sink":
        label, dz = str(rng.choice(candidates)), -float(rng.uniform(0.01, 0.03))
        scene, info["object"], info["dz_m"] = shift_z(scene, {label: dz}), label, dz
    elif kind == "tilt":
        degrees = float(rng.uniform(5.0, 10.0))
        scene, info["tilt_deg"] = _tilted(scene, degrees, rng), degrees
    else:
        top = next(iter(scene.meta["support"]))
        dz = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.01, 0.02))
        scene, info["object"], info["dz_m"] = shift_z(scene, {top: dz}), top, dz
    return gt, scene, info


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=50)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--collision", default="hull", help="collision preset of verify (hull: fast, exact for convex shapes)")
    parser.add_argument("--json", help="write every case's result here")
    args = parser.parse_args(argv)
    rows = []
    start = time.perf_counter()
    for index in range(args.cases):
        gt, scene, info = perturbed_case(index, args.frames)
        info["gt_stable"] = verify(gt, collision=args.collision).stable
        info["gt_assembled_stable"] = verify(assemble(gt), collision=args.collision).stable
        before = verify(scene, collision=args.collision)
        assembled = assemble(scene)
        after = verify(assembled, collision=args.collision)
        info.update(
            before_stable=before.stable,
            before_valid=before.valid,
            after_stable=after.stable,
            after_valid=after.valid,
            success=(not (before.stable and before.valid)) and after.stable,
            after_max_cm=round(100 * max(o.max_displacement for o in after.objects), 2),
            after_max_deg=round(max(o.max_rotation or 0.0 for o in after.objects), 1),
        )
        rows.append(info)
        print(
            f"case {index:3d} {info['kind']:<5} {info['motion']:<6} {info['layout']:<8} "
            f"before stable={before.stable!s:<5} valid={before.valid!s:<5} -> after stable={after.stable!s:<5} "
            f"valid={after.valid!s:<5} (max {info['after_max_cm']} cm, {info['after_max_deg']} deg) "
            f"{'ok' if info['success'] else 'FAIL'}; ground truth stable={info['gt_stable']}, "
            f"after assembly={info['gt_assembled_stable']}",
            flush=True,
        )
    rate = float(np.mean([r["success"] for r in rows]))
    by_kind = {k: float(np.mean([r["success"] for r in rows if r["kind"] == k])) for k in KINDS if any(r["kind"] == k for r in rows)}
    print(f"success rate: {100 * rate:.1f} % of {len(rows)} cases ({time.perf_counter() - start:.0f} s); by kind: "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in by_kind.items()))
    print(f"valid after assembly: {100 * np.mean([r['after_valid'] for r in rows]):.1f} %")
    print(f"ground truth stable: {100 * np.mean([r['gt_stable'] for r in rows]):.1f} %, "
          f"after assembly: {100 * np.mean([r['gt_assembled_stable'] for r in rows]):.1f} %")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rate": rate, "by_kind": by_kind, "cases": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
