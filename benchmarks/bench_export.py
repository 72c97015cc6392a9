"""Export of a 5-object scene, all formats: cold and warm hull cache, per-format time; CoACD presets vs convex hull.

Targets (5 scanned-size objects, 2 cores): all formats <= 30 s cold, <= 2 s warm (library time).

    python benchmarks/bench_export.py [--runs 3] [--preset default] [--faces 10000]

Objects are non-convex solids built with manifold3d booleans (mug, bowl, torus, bracket,
stool) and subdivided to about ``--faces`` triangles each, as a scan would be.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from ovow import Instance, Mesh
from ovow.export import export
from ovow.export.collision import PRESETS, decompose
from ovow.scene import make_pose
from ovow.synth.toy import toy_scene


def _dense(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    while len(mesh.faces) < faces:
        v, f = trimesh.remesh.subdivide(mesh.vertices, mesh.faces)
        mesh = trimesh.Trimesh(v, f)
    return mesh


def scanned_objects(faces: int) -> dict[str, trimesh.Trimesh]:
    c = trimesh.creation
    mug = c.cylinder(0.04, 0.1, sections=48).difference(c.cylinder(0.034, 0.1, sections=48, transform=make_pose(t=[0, 0, 0.01])))
    handle = c.torus(0.03, 0.007, major_sections=32, minor_sections=12, transform=make_pose(
        np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), [0.045, 0, 0]))
    mug = mug.union(handle)
    bowl = c.icosphere(3, 0.07).difference(c.icosphere(3, 0.064)).difference(c.box([0.2, 0.2, 0.1], transform=make_pose(t=[0, 0, 0.06])))
    torus = c.torus(0.06, 0.02, major_sections=48, minor_sections=16)
    bracket = c.box([0.12, 0.03, 0.02]).union(c.box([0.02, 0.03, 0.1], transform=make_pose(t=[0.05, 0, 0.04])))
    legs = [c.box([0.015, 0.015, 0.1], transform=make_pose(t=[x, y, -0.05])) for x in (-0.05, 0.05) for y in (-0.05, 0.05)]
    stool = c.box([0.13, 0.13, 0.02]).union(trimesh.boolean.union(legs))
    objects = {"mug": mug, "bowl": bowl, "torus": torus, "bracket": bracket, "stool": stool}
    return {k: _dense(m, faces) for k, m in objects.items()}


def bench_scene(faces: int):
    base = toy_scene(30, "rigid", 5, seed=0)
    instances = []
    for (name, tm), inst in zip(scanned_objects(faces).items(), base.instances):
        tm.vertices -= tm.bounds.mean(axis=0)
        mesh = Mesh(tm.vertices, tm.faces)
        poses = inst.poses.copy()
        poses[:, 2, 3] = -tm.vertices[:, 2].min()
        instances.append(Instance(f"{name}_{len(instances)}", inst.motion, mesh, poses))
    return base.with_instances(instances)


def _cpu() -> tuple[float, float]:
    """CPU seconds used so far by this process and by its finished children (the CoACD processes)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--preset", default="default", choices=list(PRESETS))
    parser.add_argument("--faces", type=int, default=10000)
    parser.add_argument("--formats", default="all", help="formats to write (default all)")
    parser.add_argument("--presets", type=int, default=0, metavar="N",
                        help="also time each preset against the convex hull on the first N objects")
    args = parser.parse_args()
    scene = bench_scene(args.faces)
    print(f"scene: {len(scene.instances)} objects, {[len(i.mesh.faces) for i in scene.instances]} faces, "
          f"{scene.n_frames} frames; preset {args.preset}")
    cold, warm, per_format, cpu_self, cpu_kids, warm_cpu = [], [], {}, [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for run in range(args.runs):
            cache = tmp / f"cache{run}"
            t0, (s0, k0) = time.perf_counter(), _cpu()
            report = export(scene, tmp / f"cold{run}", args.formats, collision=args.preset, cache_dir=cache)
            cold.append(time.perf_counter() - t0)
            s1, k1 = _cpu()
            cpu_self.append(s1 - s0)
            cpu_kids.append(k1 - k0)
            t0, (s0, _) = time.perf_counter(), _cpu()
            warm_report = export(scene, tmp / f"warm{run}", args.formats, collision=args.preset, cache_dir=cache)
            warm.append(time.perf_counter() - t0)
            warm_cpu.append(_cpu()[0] - s0)
            for stage, seconds in warm_report["seconds"].items():
                per_format.setdefault(stage, []).append(seconds)
            per_format.setdefault("collision (cold)", []).append(report["seconds"]["collision"])
        hulls = {k: (v["method"], v["n_hulls"]) for k, v in report["collision"]["objects"].items()}
        # cold runs use separate caches: equal files mean CoACD (seeded) and the writers are deterministic
        same = all(
            (tmp / f"cold{run}" / "scene.xml").read_bytes() == (tmp / "cold0" / "scene.xml").read_bytes()
            for run in range(args.runs)
        ) if "mjcf" in report["format"] else None
    print(f"hulls: {hulls}")
    print(f"scene.xml identical across cold runs: {same}")
    print(f"all formats, cold cache: median {statistics.median(cold):.2f} s  (runs {[round(x, 2) for x in cold]})")
    # CPU time does not grow when other work shares the cores, so it estimates an idle machine:
    # the decomposition processes split over the cores, the writers run in this process
    cores = len(os.sched_getaffinity(0))
    print(f"cold CPU: exporter {statistics.median(cpu_self):.2f} s + decomposition {statistics.median(cpu_kids):.2f} s "
          f"-> about {statistics.median(cpu_self) + statistics.median(cpu_kids) / cores:.1f} s wall on {cores} idle cores")
    print(f"all formats, warm cache: median {statistics.median(warm):.2f} s  (runs {[round(x, 2) for x in warm]}), CPU {statistics.median(warm_cpu):.2f} s")
    for stage, values in per_format.items():
        print(f"  {stage:>16}: median {statistics.median(values):.3f} s")
    if args.presets:
        print("per object, one process (s, hulls):")
        for inst in scene.instances[: args.presets]:
            row = []
            for name in ("hull", "fast", "default", "fine"):
                times = []
                for _ in range(args.runs if name == "hull" else 1):
                    hs = decompose(inst.mesh, name, cache_dir=False)
                    times.append(hs.seconds)
                row.append(f"{name} {statistics.median(times):.2f} s / {hs.n_hulls} ({hs.method})")
            print(f"  {inst.label:>10}: " + ", ".join(row))


if __name__ == "__main__":
    main()
