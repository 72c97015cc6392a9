"""MuJoCo models used to compose synthetic scenes: hull distances for placement, settling under gravity.

Collision uses MuJoCo's own convention for mesh geoms: the convex hull of each mesh.
That is exact for resting on the ground (a solid on a plane rests on its hull) and for
stacking on flat-topped supports, and conservative for placement: two hulls that do
not touch guarantee the meshes do not either.
"""

from __future__ import annotations

import numpy as np

from ovow._mujoco import import_mujoco
from ovow.errors import SimulationError

#: contact softness for settling: stiffer than MuJoCo's default 0.02 s so resting
#: penetration stays well under a millimetre (time constant must exceed 2 timesteps)
SOLREF = (0.005, 1.0)


def _mujoco():
    """MuJoCo with a headless GL chosen: the scenes composed here are rendered in the same process,
    and ``MUJOCO_GL`` only counts if set before the first import."""
    return import_mujoco(render=True)


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) MuJoCo quaternion (w, x, y, z) of a (3, 3) rotation."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat(scalar_first=True)


def pose_from(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(4, 4) pose from a position (3,) and a MuJoCo quaternion (4,) (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quat, np.float64), scalar_first=True).as_matrix()
    T[:3, 3] = pos
    return T


def compile_spec(spec, what: str):
    """``spec.compile()``, with MuJoCo's complaint turned into an error that says what to do."""
    try:
        return spec.compile()
    except ValueError as exc:  # MjSpec reports compile errors as ValueError
        raise SimulationError(
            f"MuJoCo could not build the {what}: {exc}. Meshes must be closed solids with outward faces and "
            "non-zero volume; repair or replace the offending asset"
        ) from exc


def base_spec(timestep: float = 0.002, friction: float = 0.8):
    """An ``MjSpec`` holding a large ground plane at z = 0 (geom ``ground``)."""
    mujoco = _mujoco()
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    add_ground(spec, friction)
    return spec


def add_ground(spec, friction: float) -> None:
    """Add the ground plane z = 0 (geom ``ground``) to ``spec``."""
    mujoco = _mujoco()
    spec.worldbody.add_geom(
        name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], friction=[friction, 0.005, 0.0001],
        solref=list(SOLREF),
    )


def add_mesh_body(spec, name: str, mesh, pose: np.ndarray, *, kind: str, density: float, friction: float):
    """Add ``mesh`` (trimesh, object frame) as body ``name`` at ``pose`` (4, 4).

    ``kind`` is ``free`` (a free joint: it falls and settles), ``mocap`` (moved
    kinematically) or ``fixed`` (welded to the world).
    """
    mujoco = _mujoco()
    spec.add_mesh(name=name, uservert=np.asarray(mesh.vertices).ravel().tolist(), userface=np.asarray(mesh.faces).ravel().tolist())
    body = spec.worldbody.add_body(name=name, pos=pose[:3, 3].tolist(), quat=quat_wxyz(pose[:3, :3]).tolist(), mocap=kind == "mocap")
    if kind == "free":
        body.add_freejoint()
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, density=density,
        friction=[friction, 0.005, 0.0001], solref=list(SOLREF),
    )
    return body


class HullDistance:
    """Signed distances between the convex hulls of a set of meshes at given poses.

    Parameters
    ----------
    meshes : list of trimesh meshes, object frame
    """

    def __init__(self, meshes):
        mujoco = _mujoco()
        self._mujoco = mujoco
        spec = mujoco.MjSpec()
        for i, mesh in enumerate(meshes):
            add_mesh_body(spec, f"m{i}", mesh, np.eye(4), kind="mocap", density=500.0, friction=0.8)
        self.model = compile_spec(spec, "placement model")
        self.data = mujoco.MjData(self.model)

    def set_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Move object i to ``poses[i]`` (4, 4) object-to-world."""
        for i, T in poses.items():
            self.data.mocap_pos[i] = T[:3, 3]
            self.data.mocap_quat[i] = quat_wxyz(T[:3, :3])
        self._mujoco.mj_kinematics(self.model, self.data)

    def distance(self, i: int, j: int, distmax: float = 1.0) -> float:
        """Signed hull distance (m) between objects i and j at the current poses; negative when they overlap."""
        return float(self._mujoco.mj_geomDistance(self.model, self.data, i, j, distmax, None))


def settle(meshes, poses: list[np.ndarray], *, seconds: float, timestep: float, density: float, friction: float):
    """Drop objects onto the ground and each other; return their rest poses.

    Parameters
    ----------
    meshes : list of trimesh meshes, object frame
    poses : list of (4, 4) start poses, object-to-world (slightly above their supports)
    seconds : simulated settling time

    Returns
    -------
    rest : list of (4, 4) poses after settling
    report : dict with the residual speed (m/s) and the deepest contact penetration (m)
    """
    mujoco = _mujoco()
    spec = base_spec(timestep, friction)
    for i, (mesh, pose) in enumerate(zip(meshes, poses)):
        add_mesh_body(spec, f"o{i}", mesh, pose, kind="free", density=density, friction=friction)
    model = compile_spec(spec, "settling model")
    data = mujoco.MjData(model)
    for _ in range(int(round(seconds / timestep))):
        mujoco.mj_step(model, data)
    if data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
        raise SimulationError(
            "settling the synthetic scene diverged (bad accelerations); try another seed or fewer objects"
        )
    rest = [pose_from(data.xpos[i + 1], data.xquat[i + 1]) for i in range(len(meshes))]
    dist = [data.contact[k].dist for k in range(data.ncon)]
    report = {
        "residual_speed": float(np.abs(data.qvel).max()) if model.nv else 0.0,
        "max_penetration": float(max(0.0, -min(dist))) if dist else 0.0,
    }
    return rest, report
