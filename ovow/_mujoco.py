"""Import MuJoCo, choosing a headless OpenGL backend before the first import when rendering."""

from __future__ import annotations

import os

from ovow.errors import MissingDependencyError, OvowError


def import_mujoco(render: bool = False):
    """The ``mujoco`` module. With ``render=True`` pick ``MUJOCO_GL`` (egl, then osmesa)
    unless the user set it, because MuJoCo reads it once, at import."""
    if render and "MUJOCO_GL" not in os.environ and "mujoco" not in __import__("sys").modules:
        os.environ["MUJOCO_GL"] = "egl"
    try:
        import mujoco
    except ImportError as exc:
        raise MissingDependencyError("mujoco", "simulation and rendering") from exc
    return mujoco


def make_renderer(model, height: int, width: int):
    """An offscreen ``mujoco.Renderer``, with a clear error when no GL platform works."""
    mujoco = import_mujoco(render=True)
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # GL platform errors come as several exception types
        raise OvowError(
            f"MuJoCo could not open an offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}. "
            "Install EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0) or OSMesa "
            "(apt-get install libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa before starting Python."
        ) from exc
