"""ovow: one video in, a simulation-ready 4D scene out (MJCF, URDF, USD).

``import ovow`` stays light: the data model and numpy only. Heavy libraries (torch,
open3d, mujoco, pxr, coacd) load inside the functions that need them.

>>> import ovow
>>> scene = ovow.load("scene_bundle")          # or ovow.reconstruct("rgbd_dir")
>>> model, data = ovow.load_mujoco(scene)
"""

from __future__ import annotations

from ovow.errors import OvowError
from ovow.scene import Camera, Ground, Instance, Lighting, Mesh, Motion, Scene

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "Ground",
    "Instance",
    "Lighting",
    "Mesh",
    "Motion",
    "OvowError",
    "Scene",
    "__version__",
    "assemble",
    "load",
    "load_mujoco",
    "open_sequence",
    "reconstruct",
    "verify",
]


def load(path) -> Scene:
    """Read a scene bundle folder written by :meth:`Scene.save`."""
    from ovow.io.bundle import load_bundle

    return load_bundle(path)


def open_sequence(path, **options):
    """Open an input video / RGB-D folder lazily; see :func:`ovow.io.sequence.open_sequence`."""
    from ovow.io.sequence import open_sequence as _open

    return _open(path, **options)


def reconstruct(source, config=None, **options) -> Scene:
    """Video or RGB-D sequence -> Scene (stages 1-3, then assembly); see :mod:`ovow.recon`."""
    from ovow.recon.pipeline import reconstruct as _reconstruct

    return _reconstruct(source, config=config, **options)


def assemble(scene: Scene, **options) -> Scene:
    """Physics-grounded assembly (stage 4); see :func:`ovow.physics.assemble.assemble`."""
    from ovow.physics.assemble import assemble as _assemble

    return _assemble(scene, **options)


def verify(scene: Scene, **options):
    """Step MuJoCo and report stability; see :func:`ovow.physics.verify.verify`."""
    from ovow.physics.verify import verify as _verify

    return _verify(scene, **options)


def load_mujoco(scene: Scene, **options):
    """``(MjModel, MjData)`` of the scene, as the MJCF exporter would write it."""
    from ovow.export.mjcf import load_mujoco as _load_mujoco

    return _load_mujoco(scene, **options)
