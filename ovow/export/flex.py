"""Deformable instances as MuJoCo volumetric flexes (dim 3), with the video's deformation kept.

The template surface is tetrahedralised with pytetwild (fTetWild), cached like the
collision hulls because fTetWild's output differs from run to run. The tetrahedra
become a flex made with ``MjsBody.make_flex`` (the MjSpec form of ``<flexcomp>``)
under a **mocap** body whose frame is the instance's object frame: its pose is set per
keyframe (``mpos`` / ``mquat``), so ``data.xpos`` / ``data.xquat`` of that body are the
instance's pose as for rigid bodies, and the flex nodes (slide joints in that frame)
carry only the deformation. A mocap parent has no joints, which MuJoCo requires of
the parent of an unpinned flex.

Degrees of freedom (:attr:`FlexConfig.dof`, MuJoCo 4 measurements in PLATFORM.md):

- ``"trilinear"`` (default): 3 dofs per node of a ``(c+1)^3`` grid over the bounding
  box (``c = cellcount``, 81 dofs for c = 2). Stretch, compression and shear only;
  about 60x faster than ``"full"`` (7,900 vs 136 steps/s for ~1,300 tets).
- ``"quadratic"``: a ``(2c+1)^3`` grid (375 dofs for c = 2): curved deformation modes
  too, several times slower than trilinear and needing a smaller time step.

Rest shape: the surface at the frame the model starts from (:func:`rest_shape`), so a run
from that frame starts unstrained. Recorded deformation: the node displacements that best
reproduce each frame's surface
(least squares on the interpolation weights, exact for any affine deformation) go into
the keyframes, and the exact per-frame vertices are written to ``deformation.npz``
beside ``scene.xml``, named by ``<custom><text name="ovow_deformation">``.
Elasticity needs ``integrator="discrete"`` in MuJoCo 4, which the MJCF exporter
selects whenever a scene has a deformable.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovow.errors import ExportError, require
from ovow.io.atomic import atomic_file
from ovow.scene import Instance, Mesh

#: bump when the tetrahedralisation cache layout changes
TET_CACHE_VERSION = 1
_ORDER = {"trilinear": 1, "quadratic": 2}


@dataclass(frozen=True)
class FlexConfig:
    """Flex (soft body) settings; defaults are stable for 1000 steps of 2 ms under MuJoCo 4."""

    #: "trilinear" or "quadratic" interpolation of the vertices from a node grid (see the module docstring)
    dof: str = "trilinear"
    #: cells of the node grid per axis; nodes per axis = order * cellcount + 1
    cellcount: tuple[int, int, int] = (2, 2, 2)
    #: fTetWild ideal tet edge length as a fraction of the bounding-box diagonal (resolution)
    edge_length_fac: float = 0.1
    #: Young's modulus (Pa): 5e4 is a soft rubber or foam
    young: float = 5e4
    #: Poisson's ratio (dimensionless, < 0.5)
    poisson: float = 0.3
    #: elastic damping (s)
    damping: float = 0.002
    #: collision radius of the flex elements (m). A solid that gave way to a deformable (the overlap stage) ends
    #: exactly on its surface, so the radius is how deep the flex starts inside it: 1 mm over a sponge's face
    #: tipped the light wall beside it 25-30 deg in verify (deformable seed 8), 0.2 mm 6-9 deg (ae0ce93; with the
    #: finer mesh voxels of session 8 that wall tips 17-25 deg again, see BENCHMARKS.md, Deformables)
    radius: float = 0.0002
    #: contact softness (MuJoCo solref: time constant s, damping ratio)
    solref: tuple[float, float] = (0.01, 1.0)
    #: contact impedance (MuJoCo solimp)
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.0001)

    def __post_init__(self):
        if self.dof not in _ORDER:
            raise ExportError(f"flex dof must be one of {sorted(_ORDER)}, got {self.dof!r}")
        if len(self.cellcount) != 3 or min(self.cellcount) < 1:
            raise ExportError(f"flex cellcount must be three integers >= 1, got {self.cellcount!r}")
        if not 0 <= self.poisson < 0.5:
            raise ExportError(f"flex poisson must be in [0, 0.5), got {self.poisson}")
        if self.young <= 0 or self.edge_length_fac <= 0:
            raise ExportError("flex young and edge_length_fac must be > 0")

    @property
    def order(self) -> int:
        return _ORDER[self.dof]

    def nodes_per_axis(self) -> tuple[int, int, int]:
        return tuple(self.order * c + 1 for c in self.cellcount)


# --------------------------------------------------------------------------- tetrahedra


def _tet_key(mesh: Mesh, edge_length_fac: float) -> str:
    h = hashlib.sha256(json.dumps({"v": TET_CACHE_VERSION, "edge": edge_length_fac}).encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return "tet-" + h.hexdigest()


def tetrahedralize(
    mesh: Mesh, *, edge_length_fac: float = 0.1, cache_dir: Path | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedra filling ``mesh`` (object frame) from pytetwild.

    Returns
    -------
    points : (N, 3) float64, object frame, metres
    tets : (M, 4) int64 indices into ``points``

    Cached in ``cache_dir`` (None: no cache) by a hash of the mesh and resolution.
    """
    path = None if cache_dir is None else Path(cache_dir) / f"{_tet_key(mesh, edge_length_fac)}.npz"
    if path is not None and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as data:
                return data["points"].astype(np.float64), data["tets"].astype(np.int64)
        except (OSError, ValueError, KeyError):  # a corrupt entry is recomputed
            pass
    pytetwild = require("pytetwild", "deformable export (tetrahedra)", "pytetwild[all]")
    cwd = os.getcwd()
    # fTetWild writes __tracked_surface.stl into the working directory
    with tempfile.TemporaryDirectory(prefix="ovow-tet-") as tmp:
        os.chdir(tmp)
        try:
            points, tets = pytetwild.tetrahedralize(
                np.array(mesh.vertices, dtype=np.float64), mesh.faces.astype(np.int32), edge_length_fac=edge_length_fac, quiet=True
            )
        finally:
            os.chdir(cwd)
    points, tets = np.asarray(points, dtype=np.float64), np.asarray(tets, dtype=np.int64)
    if len(tets) == 0:
        raise ExportError(
            "pytetwild produced no tetrahedra for a deformable mesh; check that it is watertight with "
            "volume, or lower FlexConfig.edge_length_fac"
        )
    if path is not None:
        try:
            with atomic_file(path) as tmp_path, open(tmp_path, "wb") as fh:
                np.savez(fh, points=points, tets=tets)
        except OSError:  # an unwritable cache must not fail the export
            pass
    return points, tets


# --------------------------------------------------------------------------- interpolation


def _basis_1d(u: np.ndarray, n: int, order: int) -> np.ndarray:
    """(P, n) piecewise Lagrange basis of ``order`` on ``n`` nodes spread over u in [0, 1]."""
    cells = (n - 1) // order
    cu = np.clip(u, 0.0, 1.0) * cells
    cell = np.minimum(np.floor(cu).astype(np.int64), cells - 1)
    s = cu - cell
    if order == 1:
        local = np.stack([1.0 - s, s], axis=1)
    else:
        local = np.stack([2.0 * (s - 0.5) * (s - 1.0), -4.0 * s * (s - 1.0), 2.0 * s * (s - 0.5)], axis=1)
    basis = np.zeros((len(u), n))
    rows = np.arange(len(u))
    for a in range(order + 1):
        basis[rows, order * cell + a] = local[:, a]
    return basis


def interpolation_weights(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, config: FlexConfig) -> np.ndarray:
    """(P, N) weights of the flex nodes for ``points`` (P, 3), as MuJoCo interpolates them.

    Nodes are ordered as MuJoCo numbers them (z fastest, then y, then x) on the grid
    spanning the box ``lo`` .. ``hi`` (the flex's bounding box in the parent frame).
    """
    nx, ny, nz = config.nodes_per_axis()
    u = (np.asarray(points, dtype=np.float64) - lo) / np.maximum(hi - lo, 1e-12)
    bx, by, bz = (_basis_1d(u[:, d], n, config.order) for d, n in enumerate((nx, ny, nz)))
    return np.einsum("pi,pj,pk->pijk", bx, by, bz).reshape(len(u), -1)


def node_grid(lo: np.ndarray, hi: np.ndarray, config: FlexConfig) -> np.ndarray:
    """(N, 3) rest positions of the nodes, in MuJoCo's order."""
    axes = [np.linspace(lo[d], hi[d], n) for d, n in enumerate(config.nodes_per_axis())]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def rest_shape(instance: Instance, frame: int) -> Mesh:
    """The flex's stress-free shape: the instance's surface at ``frame``, the frame the model starts from.

    A model starts at rest from a video frame (``ovow verify``); with the template (the shape at
    the tracker's anchor) as the rest shape instead, the flex would start strained by the
    shape change between anchor and start frame (tracking noise on a still object, or a real
    squash) and spring back against its neighbours: a reconstructed sponge 3 mm off its
    template toppled the wall beside it.
    """
    if instance.vertices is None:
        return instance.mesh
    return instance.mesh.with_vertices(instance.vertices[frame])


def node_displacements(instance: Instance, points: np.ndarray, rest: np.ndarray, config: FlexConfig) -> np.ndarray:
    """(T, N, 3) node displacements (object frame, metres) that reproduce each frame's surface.

    ``points`` are the flex's tetrahedra points, ``rest`` (V, 3) the surface they were made
    from (:func:`rest_shape`). Least squares of the
    interpolated rest surface against ``instance.vertices[t]``, solved as a global affine fit
    plus the minimum-norm correction, so nodes that no surface vertex constrains follow the
    affine part (and affine deformations are exact).
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    nodes = node_grid(lo, hi, config)
    W = interpolation_weights(rest, lo, hi, config)
    W_pinv = np.linalg.pinv(W)
    X = np.hstack([rest, np.ones((len(rest), 1))])
    out = np.empty((instance.n_frames, len(nodes), 3))
    for t in range(instance.n_frames):
        target = instance.vertices[t]
        affine, *_ = np.linalg.lstsq(X, target, rcond=None)
        moved = np.hstack([nodes, np.ones((len(nodes), 1))]) @ affine
        moved += W_pinv @ (target - W @ moved)
        out[t] = moved - nodes
    return out


# --------------------------------------------------------------------------- MjSpec

#: name suffix of the temporary mesh asset that carries a flex's tetrahedra into ``make_flex``
TET_HELPER_SUFFIX = "__tets"


def add_flex(spec, body, name: str, instance: Instance, points: np.ndarray, tets: np.ndarray, config: FlexConfig):
    """Add the flex ``name`` of ``instance`` under ``body`` (a jointless / mocap body in ``spec``).

    ``points`` (N, 3) object frame and ``tets`` (M, 4) from :func:`tetrahedralize`.
    Returns the ``MjsFlex``; its nodes are bodies ``<name>_<i>_<j>_<k>``, each with three
    slide joints (x, y, z of ``body``'s frame).
    """
    from ovow.export.materials import base_rgba

    helper = spec.add_mesh(name=f"{name}{TET_HELPER_SUFFIX}")
    helper.usernode = points.ravel().tolist()
    helper.uservert = points.ravel().tolist()
    helper.usertet = tets.ravel().tolist()
    flex = body.make_flex(
        name,
        type="mesh",
        dim=3,
        dof=config.dof,
        cellcount=list(config.cellcount),
        mesh=helper.name,
        mass=instance.effective_mass(),
        radius=config.radius,
    )
    # make_flex copied the tetrahedra; build_spec deletes the helper asset (TET_HELPER_SUFFIX) once every
    # flex is made: deleting it here breaks the next make_flex in a spec that holds other meshes (MuJoCo 4.0.1)
    flex.young = config.young
    flex.poisson = config.poisson
    flex.damping = config.damping
    flex.friction = [instance.friction, 0.005, 0.0001]
    flex.solref = list(config.solref)
    flex.solimp = list(config.solimp) + [0.5, 2.0]
    flex.selfcollide = 0  # mjFLEXSELF_NONE: a single soft body does not collide with itself
    flex.rgba = base_rgba(instance.mesh).tolist()
    flex.group = 2
    return flex
