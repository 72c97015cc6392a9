"""Exporters ``Scene -> files``: MJCF, URDF, USD, and the collision hulls they share.

>>> from ovow.export import export
>>> report = export(scene, "out", formats="all")      # out/scene.xml, out/scene.urdf, out/scene.usd

Every exporter is deterministic (the same scene gives the same scene files and assets;
only the timings in ``export_report.json`` change; for deformables this holds through
the tetrahedra cache, because fTetWild itself differs run to run) and atomic (a
temporary folder renamed into place). The convex hulls are computed once (cached on disk, see
:mod:`ovow.export.collision`) and shared by all formats.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path

from ovow.errors import ExportError

#: formats ``export`` knows, in the order they are written
FORMATS = ("mjcf", "urdf", "usd")
#: the main file of each format inside OUT
MAIN_FILE = {"mjcf": "scene.xml", "urdf": "scene.urdf", "usd": "scene.usd"}

__all__ = ["FORMATS", "export", "load_mujoco", "to_mjcf", "to_urdf", "to_usd"]


def to_mjcf(scene, out, **options) -> Path:
    """MJCF into the new folder ``out``; see :func:`ovow.export.mjcf.to_mjcf`."""
    from ovow.export.mjcf import to_mjcf as _to_mjcf

    return _to_mjcf(scene, out, **options)


def to_urdf(scene, out, **options) -> Path:
    """URDF into the new folder ``out``; see :func:`ovow.export.urdf.to_urdf`."""
    from ovow.export.urdf import to_urdf as _to_urdf

    return _to_urdf(scene, out, **options)


def to_usd(scene, out, **options) -> Path:
    """USD into the new folder ``out``; see :func:`ovow.export.usd.to_usd`."""
    from ovow.export.usd import to_usd as _to_usd

    return _to_usd(scene, out, **options)


def load_mujoco(scene, **options):
    """``(MjModel, MjData)`` without files; see :func:`ovow.export.mjcf.load_mujoco`."""
    from ovow.export.mjcf import load_mujoco as _load_mujoco

    return _load_mujoco(scene, **options)


def write_report(folder: Path, report: dict) -> None:
    """Write ``report`` as ``folder/export_report.json`` (sorted keys, so equal reports give equal bytes)."""
    (Path(folder) / "export_report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")


def export_one(scene, out, fmt: str, write, *, collision="default", cache_dir=None, hulls: dict | None = None) -> Path:
    """Decompose ``scene`` (unless ``hulls`` are given) and write one format into the new folder ``out`` atomically.

    ``write(tmp, hulls, cache)`` writes the format's files into the temporary folder ``tmp`` and returns its
    report entry; a ``collision`` key in that entry becomes the report's ``collision``, otherwise the report
    describes all of ``hulls``. Returns ``out`` as a :class:`~pathlib.Path`.
    """
    from ovow.export.collision import collision_report, resolve_cache_dir, scene_hulls
    from ovow.io.atomic import atomic_dir

    cache = resolve_cache_dir(cache_dir)
    if hulls is None:
        hulls = scene_hulls(scene, collision, cache_dir=cache)
    out = Path(out)
    with atomic_dir(out) as tmp:
        entry = write(tmp, hulls, cache)
        collision_info = entry.pop("collision") if "collision" in entry else collision_report(hulls)
        write_report(tmp, {"format": [fmt], fmt: entry, "collision": collision_info})
    return out


def resolve_formats(formats: str | Iterable[str]) -> list[str]:
    """``"all"``, one name, a comma-separated string or a list -> known format names in :data:`FORMATS` order."""
    if isinstance(formats, str):
        formats = FORMATS if formats == "all" else [f.strip() for f in formats.split(",") if f.strip()]
    wanted = [str(f).lower() for f in formats]
    unknown = sorted(set(wanted) - set(FORMATS))
    if unknown or not wanted:
        raise ExportError(f"unknown export format(s) {unknown or wanted}; choose from {list(FORMATS)} or 'all'")
    return [f for f in FORMATS if f in wanted]


def export(
    scene,
    out,
    formats: str | Iterable[str] = "all",
    *,
    frame: int = 0,
    fix_static: bool = False,
    collision="default",
    cache_dir=None,
    hulls: dict | None = None,
    mjcf_config=None,
    workers: int | None = None,
) -> dict:
    """Write ``scene`` in each of ``formats`` into the new folder ``out`` (atomically) and return the report.

    Parameters
    ----------
    scene : :class:`ovow.Scene`
    out : folder to create (must not exist, or be empty); on failure nothing is left there
    formats : "all", "mjcf", "urdf", "usd", a comma-separated string or a list
    frame : video frame for the formats that hold one state (MJCF's default state, URDF poses)
    fix_static : weld static instances (MJCF, URDF) / make them kinematic (USD)
    collision : hull preset of :data:`ovow.export.collision.PRESETS`, or a ``CollisionPreset``
    cache_dir : hull cache: None for the default (``$OVOW_CACHE`` or ``~/.cache/ovow``), False for none
    hulls : precomputed ``{label: HullSet}`` (skips the decomposition)
    mjcf_config : :class:`ovow.export.mjcf.MjcfConfig`
    workers : processes for the decomposition (default: the usable cores)

    Returns
    -------
    report : the content of ``out/export_report.json``: ``format`` (list), one entry per
        format, ``collision`` (per-object method, hull count, seconds, fallbacks),
        ``seconds`` (per stage) and ``paths`` (main file of each format)
    """
    from ovow.export.collision import collision_report, resolve_cache_dir, scene_hulls
    from ovow.io.atomic import atomic_dir

    wanted = resolve_formats(formats)
    cache = resolve_cache_dir(cache_dir)
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    if hulls is None:
        hulls = scene_hulls(scene, collision, cache_dir=cache, workers=workers)
    seconds["collision"] = time.perf_counter() - start
    out = Path(out)
    report: dict = {"format": wanted}
    with atomic_dir(out) as tmp:
        for fmt in wanted:
            start = time.perf_counter()
            if fmt == "mjcf":
                from ovow.export.mjcf import write_mjcf

                report["mjcf"] = write_mjcf(
                    scene, tmp, hulls, frame=frame, fix_static=fix_static, cache_dir=cache, config=mjcf_config
                )
                report["mjcf"].pop("collision")
            elif fmt == "urdf":
                from ovow.export.urdf import write_urdf

                report["urdf"] = write_urdf(scene, tmp, hulls, frame=frame, fix_static=fix_static)
            else:
                from ovow.export.usd import write_usd

                report["usd"] = write_usd(scene, tmp, hulls, fix_static=fix_static)
            seconds[fmt] = time.perf_counter() - start
        report["collision"] = collision_report({label: hulls[label] for label in scene.labels})
        report["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
        write_report(tmp, report)
    report["paths"] = {fmt: str(out / MAIN_FILE[fmt]) for fmt in wanted}
    return report
