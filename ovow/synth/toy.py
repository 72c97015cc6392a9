"""Tiny analytic scenes for unit tests: primitives resting on z = 0, no rendering.

``toy_scene`` builds in milliseconds, so tests of exporters, physics and metrics do not
need the MuJoCo renderer. Full synthetic videos come from :mod:`ovow.synth.compose`.
"""

from __future__ import annotations

import numpy as np

from ovow.scene import Camera, Instance, Mesh, Motion, Scene, make_pose

_SHAPES = ("box", "cylinder", "sphere", "capsule")


def _primitive(kind: str, rng: np.random.Generator):
    import trimesh

    if kind == "box":
        mesh = trimesh.creation.box(rng.uniform(0.05, 0.15, 3))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.03, 0.06), height=rng.uniform(0.06, 0.15), sections=32)
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.03, 0.06))
    else:
        mesh = trimesh.creation.capsule(height=rng.uniform(0.04, 0.1), radius=rng.uniform(0.02, 0.04), count=[16, 16])
    colour = np.append(rng.integers(40, 255, 3), 255).astype(np.uint8)
    return Mesh(mesh.vertices, mesh.faces, vertex_colors=np.tile(colour, (len(mesh.vertices), 1)))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world-to-camera (OpenCV: +Z forward, +Y down) for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(x, np.float64) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: pick any right vector
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    return make_pose(R, -R @ eye)


def toy_scene(n_frames: int = 5, motion: str = "rigid", n_objects: int = 3, seed: int = 0, size: int = 128) -> Scene:
    """Primitives resting on the ground (z = 0), spaced apart; with ``motion="rigid"``
    the first object slides along +X and turns about Z. Deterministic for ``seed``."""
    rng = np.random.default_rng(seed)
    instances = []
    for i in range(n_objects):
        kind = _SHAPES[i % len(_SHAPES)]
        mesh = _primitive(kind, rng)
        # object frame at the mesh centre; lift so the lowest vertex touches z = 0
        lift = -mesh.vertices[:, 2].min()
        angle = 2 * np.pi * i / n_objects
        xy = 0.25 * np.array([np.cos(angle), np.sin(angle)])
        base = make_pose(t=[xy[0], xy[1], lift])
        poses = np.repeat(base[None], n_frames, axis=0)
        inst_motion = Motion.STATIC
        if motion == "rigid" and i == 0:
            inst_motion = Motion.RIGID
            for t in range(n_frames):
                yaw = 0.3 * t / max(n_frames - 1, 1)
                c, s = np.cos(yaw), np.sin(yaw)
                R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
                poses[t] = make_pose(R, [xy[0] + 0.1 * t / max(n_frames - 1, 1), xy[1], lift])
        instances.append(Instance(f"{kind}_{i}", inst_motion, mesh, poses))
    f = size * 1.2
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    E = look_at([0.0, -0.6, 0.7], [0.0, 0.0, 0.0])
    camera = Camera.static(K, n_frames, size, size, world_to_camera=E)
    return Scene(tuple(instances), camera, fps=30.0, meta={"source": "ovow.synth.toy", "seed": seed})
