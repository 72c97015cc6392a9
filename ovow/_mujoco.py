"""Import MuJoCo with a headless OpenGL backend chosen before the first import.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so every ovow module
imports it through :func:`import_mujoco`: a later renderer then works even if the first
use was a plain simulation.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import sys

from ovow.errors import MissingDependencyError, OvowError

log = logging.getLogger("ovow")


def _choose_gl() -> None:
    """Pick EGL, else OSMesa, unless the user chose (``MUJOCO_GL``) or a display exists."""
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules or os.environ.get("DISPLAY"):
        return
    for name, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = name
            log.debug("MUJOCO_GL=%s chosen for headless rendering", name)
            return


def import_mujoco(render: bool = False):
    """The ``mujoco`` module, with a headless GL platform chosen first (see module docstring).

    ``render`` is kept for readability at call sites that go on to render.
    """
    _choose_gl()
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
