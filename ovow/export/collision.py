"""Collision geometry shared by every exporter: CoACD convex decomposition, cached on disk.

Each object's watertight mesh is split into convex hulls with CoACD (approximate
convex decomposition) using a named quality preset. Decompositions run in separate
processes, several objects at once, each with a time limit: a process past its limit
is killed and that object falls back to the convex hull of its mesh. The fallback is
never silent: :class:`HullSet` records ``method="convex_hull_fallback"`` with the
reason, and every exporter writes :func:`collision_report` into its export report.

A mesh that is already convex (its hull holds no more than
:data:`CONVEX_TOLERANCE` extra volume) skips CoACD: one hull is the exact answer.

Results are cached under :func:`default_cache_dir` by a hash of the mesh bytes, the
preset and the CoACD version, so exporting the same scene again does no decomposition.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ovow.errors import ExportError, require
from ovow.io.atomic import atomic_file
from ovow.scene import Mesh, Scene

#: bump when the cache entry layout or the hull post-processing changes
CACHE_VERSION = 1
#: relative extra volume of the convex hull below which a mesh counts as convex
CONVEX_TOLERANCE = 0.01
#: hulls smaller than this fraction of the mesh volume are dropped (CoACD slivers)
MIN_HULL_FRACTION = 1e-5


@dataclass(frozen=True)
class CollisionPreset:
    """CoACD parameters for one quality level (CoACD's own names, plus the input budget and time limit)."""

    #: concavity threshold: lower gives more, tighter hulls (CoACD default 0.05)
    threshold: float
    #: most hulls per object after merging; -1 for no limit
    max_convex_hull: int
    #: simplify each hull to at most ``max_ch_vertex`` vertices (CoACD only applies the limit when set)
    decimate: bool
    #: most vertices per hull (fewer is faster to collide)
    max_ch_vertex: int
    #: seconds per object before it falls back to its convex hull
    timeout_s: float
    #: CoACD random seed: fixed so the same mesh gives the same hulls
    seed: int = 0
    #: meshes with more faces are simplified to this many (quadric decimation) before CoACD; 0 keeps all.
    #: CoACD's cost grows with the face count, and hulls need no scan-level detail
    max_input_faces: int = 0
    #: CoACD surface samples per concavity evaluation
    resolution: int = 2000
    #: Monte-Carlo tree search iterations per cut (the main cost)
    mcts_iterations: int = 150
    #: Monte-Carlo tree search depth (cuts looked ahead)
    mcts_max_depth: int = 3
    #: voxel resolution of CoACD's manifold repair, used only for meshes that are not watertight
    preprocess_resolution: int = 50

    def coacd_kwargs(self) -> dict:
        """Keyword arguments for ``coacd.run_coacd`` (``preprocess_mode`` is chosen per mesh)."""
        kwargs = asdict(self)
        kwargs.pop("timeout_s")
        kwargs.pop("max_input_faces")
        return kwargs


#: Named presets, coarse to fine. "hull" is the plain convex hull (no CoACD).
#: Wall time per object (20-30k-face solids, one process on a shared 2-core machine, see
#: benchmarks/bench_export.py): hull 0.01-0.03 s; fast 1-7 s; default 2-16 s; fine 4-48 s.
PRESETS: dict[str, CollisionPreset] = {
    "hull": CollisionPreset(threshold=1.0, max_convex_hull=1, decimate=False, max_ch_vertex=256, timeout_s=10.0),
    "fast": CollisionPreset(
        threshold=0.2,
        max_convex_hull=8,
        decimate=True,
        max_ch_vertex=32,
        timeout_s=30.0,
        max_input_faces=1000,
        resolution=1000,
        mcts_iterations=40,
        mcts_max_depth=2,
    ),
    "default": CollisionPreset(
        threshold=0.1,
        max_convex_hull=16,
        decimate=True,
        max_ch_vertex=64,
        timeout_s=60.0,
        max_input_faces=2000,
        resolution=1000,
        mcts_iterations=60,
    ),
    "fine": CollisionPreset(
        threshold=0.05, max_convex_hull=32, decimate=True, max_ch_vertex=128, timeout_s=300.0, max_input_faces=8000
    ),
}


@dataclass(frozen=True, eq=False)
class HullSet:
    """Convex collision hulls of one mesh.

    Attributes
    ----------
    hulls : tuple of (vertices (n, 3) float64 object frame metres, faces (m, 3) int64),
        each convex and closed with outward faces
    method : "coacd", "convex_hull" (chosen: preset "hull" or an already convex mesh) or
        "convex_hull_fallback" (CoACD failed or timed out; see ``fallback_reason``)
    seconds : wall time this call spent on the mesh (cache reads included)
    fallback_reason : why CoACD's result was not used, or None
    cached : True when read from the cache
    clipped_by : labels of the neighbours these hulls were clipped against (see :mod:`ovow.export.hullfit`)
    """

    hulls: tuple[tuple[np.ndarray, np.ndarray], ...]
    method: str
    seconds: float
    fallback_reason: str | None = None
    cached: bool = False
    clipped_by: tuple[str, ...] = ()

    def __post_init__(self):
        frozen = []
        for v, f in self.hulls:
            v = np.array(v, dtype=np.float64)
            f = np.array(f, dtype=np.int64)
            v.setflags(write=False)
            f.setflags(write=False)
            frozen.append((v, f))
        object.__setattr__(self, "hulls", tuple(frozen))

    @property
    def n_hulls(self) -> int:
        return len(self.hulls)


def default_cache_dir() -> Path:
    """``$OVOW_CACHE/hulls`` when ``OVOW_CACHE`` is set, else ``~/.cache/ovow/hulls``."""
    root = os.environ.get("OVOW_CACHE")
    return Path(root) / "hulls" if root else Path.home() / ".cache" / "ovow" / "hulls"


def resolve_cache_dir(cache_dir: Path | str | bool | None) -> Path | None:
    """None: the default cache; False: no cache; a path: that folder."""
    if cache_dir is False:
        return None
    if cache_dir is None or cache_dir is True:
        return default_cache_dir()
    return Path(cache_dir)


def resolve_preset(preset: str | CollisionPreset) -> CollisionPreset:
    if isinstance(preset, CollisionPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ExportError(f"unknown collision preset {preset!r}; choose one of {sorted(PRESETS)}") from None


# --------------------------------------------------------------------------- geometry


def _convex_hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Closed convex hull with outward faces, or None when the points span no volume."""
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(np.asarray(vertices, dtype=np.float64))
    except Exception:  # qhull raises its own error types for flat or too few points
        return None
    if len(hull.faces) < 4 or hull.volume <= 0:
        return None
    return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int64)


def _hull_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _clean_parts(parts, mesh_volume: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Re-hull every CoACD part (outward, closed, convex) and drop slivers, in a stable order."""
    out = []
    for v, _ in parts:
        hull = _convex_hull(v)
        if hull is not None and _hull_volume(*hull) > MIN_HULL_FRACTION * mesh_volume:
            out.append(hull)
    # order by centroid so the hull list does not depend on CoACD's internal order
    out.sort(key=lambda h: tuple(np.round(h[0].mean(axis=0), 9)))
    return out


def _simplify(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (VTK, shipped with pyvista) to about ``target`` faces."""
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    points = vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(vertices, dtype=np.float64), deep=True))
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True), numpy_to_vtkIdTypeArray(faces.astype(np.int64).ravel(), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(cells)
    decimate = vtkQuadricDecimation()
    decimate.SetInputData(poly)
    decimate.SetTargetReduction(1.0 - target / len(faces))
    decimate.Update()
    out = decimate.GetOutput()
    return (
        vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64),
        vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64),
    )


def _run_coacd(vertices: np.ndarray, faces: np.ndarray, kwargs: dict, max_input_faces: int = 0):
    """CoACD parts [(vertices, faces), ...] of a mesh, simplified first when it has more than ``max_input_faces``."""
    from ovow.scene import edges_watertight

    if max_input_faces and len(faces) > max_input_faces:
        small = _simplify(vertices, faces, max_input_faces)
        if edges_watertight(small[1]):  # keep the original if decimation opened the surface
            vertices, faces = small
    coacd = require("coacd", "convex decomposition (ovow export)")  # after VTK: import order matters for some builds
    coacd.set_log_level("error")
    # CoACD's manifold repair (a voxel remesh) is the slow part and only needed for open meshes
    mode = "off" if edges_watertight(faces) else "auto"
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), preprocess_mode=mode, **kwargs)
    return [(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)) for v, f in parts]


def _child_main(src: str, dst: str) -> None:
    """Child-process entry (``python -c``): read the mesh and parameters from ``src``, write parts to ``dst``.

    A separate interpreter rather than ``multiprocessing`` so that user scripts without an
    ``if __name__ == "__main__"`` guard still work, and so a stuck CoACD can be killed.
    """
    with np.load(src, allow_pickle=False) as data:
        vertices, faces, kwargs = data["vertices"], data["faces"], json.loads(str(data["kwargs"]))
        max_input_faces = int(data["max_input_faces"])
    parts = _run_coacd(vertices, faces, kwargs, max_input_faces)
    arrays = {}
    for i, (v, f) in enumerate(parts):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    with open(dst + ".tmp", "wb") as fh:
        np.savez(fh, n=np.array(len(parts)), **arrays)
    os.replace(dst + ".tmp", dst)


# --------------------------------------------------------------------------- cache


def _key(mesh: Mesh, preset: CollisionPreset, *, fallback: bool) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:  # not ``import coacd``: loading it in this process breaks a later ``import open3d``
        coacd_version = version("coacd")
    except PackageNotFoundError:
        coacd_version = "?"
    h = hashlib.sha256()
    params = asdict(preset)
    params.pop("timeout_s")
    if fallback:  # a fallback depends on the time limit; a CoACD result does not
        params["timeout_s"] = preset.timeout_s
    header = {"v": CACHE_VERSION, "coacd": coacd_version, "params": params, "fallback": fallback}
    h.update(json.dumps(header, sort_keys=True).encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()


def _cache_read(cache_dir: Path | None, key: str) -> HullSet | None:
    if cache_dir is None:
        return None
    path = cache_dir / f"{key}.npz"
    if not path.is_file():
        return None
    start = time.perf_counter()
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            hulls = tuple((data[f"v{i}"], data[f"f{i}"]) for i in range(meta["n"]))
    except (OSError, ValueError, KeyError):  # a corrupt entry is recomputed, not trusted
        return None
    return HullSet(hulls, meta["method"], time.perf_counter() - start, meta["fallback_reason"], cached=True)


def _cache_write(cache_dir: Path | None, key: str, hs: HullSet) -> None:
    if cache_dir is None:
        return
    arrays = {}
    for i, (v, f) in enumerate(hs.hulls):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    meta = {"n": len(hs.hulls), "method": hs.method, "fallback_reason": hs.fallback_reason}
    try:
        with atomic_file(cache_dir / f"{key}.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
    except OSError:  # a read-only cache slows the next export down; it must not fail this one
        pass


# --------------------------------------------------------------------------- decomposition


@dataclass
class _Job:
    mesh: Mesh
    preset: CollisionPreset
    name: str
    hull: tuple[np.ndarray, np.ndarray] | None = None
    start: float = 0.0
    proc: subprocess.Popen | None = None
    workdir: Path | None = None
    result: HullSet | None = None


def _prepare(job: _Job, cache_dir: Path | None) -> None:
    """Cache lookup and the cases that need no CoACD; sets ``job.result`` when done."""
    start = time.perf_counter()
    for fallback in (False, True):
        cached = _cache_read(cache_dir, _key(job.mesh, job.preset, fallback=fallback))
        if cached is not None:
            job.result = cached
            return
    job.hull = _convex_hull(job.mesh.vertices)
    if job.hull is None:
        raise ExportError(
            f"{job.name}: its mesh spans no volume (flat or degenerate), so it has no collision hull; "
            "give it a solid, watertight mesh"
        )
    volume = abs(job.mesh.volume) if job.mesh.watertight else 0.0
    hull_volume = _hull_volume(*job.hull)
    if job.preset.max_convex_hull == 1 or (volume > 0 and hull_volume <= (1 + CONVEX_TOLERANCE) * volume):
        job.result = HullSet((job.hull,), "convex_hull", time.perf_counter() - start)
        _cache_write(cache_dir, _key(job.mesh, job.preset, fallback=False), job.result)


def _finish(job: _Job, parts, reason: str | None, cache_dir: Path | None, *, timed_out: bool = False) -> None:
    """Record CoACD's parts, or the convex-hull fallback and why. Only time-outs are cached as
    fallbacks: a crash or a missing package may be gone next time."""
    seconds = time.perf_counter() - job.start
    hulls = _clean_parts(parts, abs(job.mesh.volume)) if parts is not None else []
    if parts is not None and not hulls:
        reason = "CoACD returned no hull with volume"
    if reason is None:
        job.result = HullSet(tuple(hulls), "coacd", seconds)
        _cache_write(cache_dir, _key(job.mesh, job.preset, fallback=False), job.result)
    else:
        job.result = HullSet((job.hull,), "convex_hull_fallback", seconds, fallback_reason=reason)
        if timed_out:
            _cache_write(cache_dir, _key(job.mesh, job.preset, fallback=True), job.result)


def _die_with_parent() -> None:
    """In the child before exec (Linux): get SIGKILL when the exporting process dies, so no CoACD outlives it."""
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _start(job: _Job, tmp: Path, index: int) -> None:
    job.workdir = tmp / f"job{index}"
    job.workdir.mkdir()
    np.savez(
        job.workdir / "in.npz",
        vertices=job.mesh.vertices,
        faces=job.mesh.faces,
        kwargs=np.array(json.dumps(job.preset.coacd_kwargs())),
        max_input_faces=np.array(job.preset.max_input_faces),
    )
    code = "import sys; from ovow.export.collision import _child_main; _child_main(sys.argv[1], sys.argv[2])"
    # the child must import this ovow even when it is run from a source tree, not installed
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([root, env["PYTHONPATH"]]) if env.get("PYTHONPATH") else root
    with open(job.workdir / "stderr.txt", "wb") as err:
        job.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(job.workdir / "in.npz"), str(job.workdir / "out.npz")],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,  # CoACD logs to stdout
            stderr=err,
            env=env,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
    job.start = time.perf_counter()


def _collect(job: _Job) -> tuple[list | None, str | None]:
    """The parts a finished child wrote, or None and why there are none."""
    out = job.workdir / "out.npz"
    if job.proc.returncode == 0 and out.is_file():
        with np.load(out, allow_pickle=False) as data:
            return [(data[f"v{i}"], data[f"f{i}"]) for i in range(int(data["n"]))], None
    lines = (job.workdir / "stderr.txt").read_text(errors="replace").strip().splitlines()
    return None, f"CoACD failed (exit code {job.proc.returncode}): {lines[-1] if lines else 'no message'}"


def _run_jobs(jobs: list[_Job], workers: int, cache_dir: Path | None) -> None:
    """Run CoACD for every job without a result, ``workers`` processes at a time, each under its time limit."""
    from ovow.progress import progress

    pending = [j for j in jobs if j.result is None]
    if not pending:
        return
    running: list[_Job] = []
    done = iter(progress(range(len(pending)), "convex decomposition"))
    next(done, None)  # the progress generator reports an item when asked for the next one
    with tempfile.TemporaryDirectory(prefix="ovow-coacd-") as tmp:
        index = 0
        try:
            while pending or running:
                while pending and len(running) < workers:
                    _start(pending[0], Path(tmp), index)
                    running.append(pending.pop(0))
                    index += 1
                time.sleep(0.02)
                for job in list(running):
                    timed_out = False
                    if job.proc.poll() is not None:
                        parts, reason = _collect(job)
                    elif time.perf_counter() - job.start >= job.preset.timeout_s:
                        job.proc.kill()
                        job.proc.wait()
                        parts, reason = None, f"CoACD exceeded the {job.preset.timeout_s:g} s limit"
                        timed_out = True
                    else:
                        continue
                    _finish(job, parts, reason, cache_dir, timed_out=timed_out)
                    running.remove(job)
                    next(done, None)
        finally:  # on error or interrupt no CoACD process outlives the export
            for job in running:
                job.proc.kill()
                job.proc.wait()
    next(done, None)


def _workers(workers: int | None, n: int) -> int:
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            workers = os.cpu_count() or 1
    return max(1, min(int(workers), n))


def decompose(
    mesh: Mesh, preset: str | CollisionPreset = "default", *, cache_dir: Path | str | bool | None = None
) -> HullSet:
    """Convex hulls of ``mesh`` (object frame) with a preset from :data:`PRESETS` or a custom one.

    ``cache_dir``: None for :func:`default_cache_dir`, False for no cache, or a folder.
    """
    cache_dir = resolve_cache_dir(cache_dir)
    job = _Job(mesh, resolve_preset(preset), "mesh")
    _prepare(job, cache_dir)
    _run_jobs([job], 1, cache_dir)
    return job.result


def scene_hulls(
    scene: Scene,
    preset: str | CollisionPreset = "default",
    *,
    cache_dir: Path | str | bool | None = None,
    workers: int | None = None,
    fit: bool = True,
) -> dict[str, HullSet]:
    """``{label: HullSet}`` for every instance, decomposed in parallel across ``workers`` processes
    (default: the usable cores). Deformables get the hulls of their template mesh (exporters
    that simulate them as flex bodies do not use them). Identical meshes are decomposed once.
    ``cache_dir`` as for :func:`decompose`. ``fit``: clip the hulls of objects at rest together
    where they overlap (:func:`ovow.export.hullfit.fit_hulls`); the cache holds the unfitted
    decomposition, a function of the mesh alone, and the fit (which depends on the poses) runs each call."""
    from ovow.export.hullfit import fit_hulls

    preset = resolve_preset(preset)
    cache_dir = resolve_cache_dir(cache_dir)
    jobs: dict[str, _Job] = {}
    by_label: dict[str, _Job] = {}
    for inst in scene.instances:
        key = _key(inst.mesh, preset, fallback=False)
        if key not in jobs:
            jobs[key] = _Job(inst.mesh, preset, f"instance {inst.label!r}")
            _prepare(jobs[key], cache_dir)
        by_label[inst.label] = jobs[key]
    todo = [j for j in jobs.values() if j.result is None]
    _run_jobs(todo, _workers(workers, len(todo)), cache_dir)
    hulls = {label: job.result for label, job in by_label.items()}
    return fit_hulls(scene, hulls) if fit else hulls


def collision_report(hulls: dict[str, HullSet]) -> dict:
    """JSON-able summary ``{"objects": {label: {...}}, "fallbacks": [labels], "seconds": total}``."""
    objects = {
        label: {
            "method": hs.method,
            "n_hulls": hs.n_hulls,
            "seconds": round(hs.seconds, 3),
            "cached": hs.cached,
            "fallback_reason": hs.fallback_reason,
            "clipped_by": list(hs.clipped_by),
        }
        for label, hs in sorted(hulls.items())
    }
    return {
        "objects": objects,
        "fallbacks": sorted(label for label, hs in hulls.items() if hs.method == "convex_hull_fallback"),
        "seconds": round(sum(hs.seconds for hs in hulls.values()), 3),
    }


def with_timeout(preset: str | CollisionPreset, timeout_s: float) -> CollisionPreset:
    """``preset`` with another per-object time limit."""
    return replace(resolve_preset(preset), timeout_s=float(timeout_s))
