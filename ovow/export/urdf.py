"""URDF export: ``OUT/scene.urdf`` plus one ``OUT/<name>.urdf`` per instance, meshes in ``OUT/meshes/``.

Every instance is one link whose frame is the instance's object frame: the visual is
its watertight mesh (OBJ, vertex colours or an MTL texture carried along), each convex
hull of its collision decomposition is one ``<collision>``, and ``<inertial>`` holds
the mass, the centre of mass as origin and the full inertia tensor about it in the
object axes. The scene file adds a ``world`` link and one joint per instance, floating
(fixed for static instances with ``fix_static``), whose origin is the instance's pose
at one video frame. URDF holds no animation, so the other frames are not exported; a
deformable instance gets its template mesh and a warning in the report.

Client notes (measured, see PLATFORM.md): yourdfpy merges a link's collision meshes
unless ``force_collision_mesh=False``; pybullet turns floating joints into fixed ones,
so load the per-instance files, and reports the centre of mass as the base position;
MuJoCo drops URDF visuals unless told otherwise, which the ``<mujoco>`` block does.
URDF has no ground: add a plane at the scene's ground (z = 0 after assembly).
"""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ovow.export.materials import base_rgba, format_rgba
from ovow.scene import Instance, Motion, Scene

#: link name of the fixed world frame in ``scene.urdf``
WORLD_LINK = "world"
#: names an instance may not take: the world link, and the stem of ``scene.urdf``
RESERVED_NAMES = (WORLD_LINK, "scene")
#: folder (relative to OUT) holding the URDF mesh files
MESH_DIR = "meshes"


def _num(x) -> str:
    """Shortest repr that reads back as the same float64, so poses survive the file exactly."""
    return repr(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0


def _vec(values) -> str:
    return " ".join(_num(v) for v in values)


def pose_to_xyz_rpy(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """URDF ``xyz`` (3,) and ``rpy`` (3,) radians of a (4, 4) SE(3) transform.

    URDF rpy are fixed-axis roll, pitch, yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        # at pitch +-90 deg scipy warns that roll and yaw are not unique; any split is exact
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_matrix(pose[:3, :3]).as_euler("xyz")
    return np.asarray(pose[:3, 3], dtype=np.float64), rpy


def _origin(parent: ET.Element, pose: np.ndarray) -> None:
    xyz, rpy = pose_to_xyz_rpy(pose)
    ET.SubElement(parent, "origin", xyz=_vec(xyz), rpy=_vec(rpy))


def _mujoco_block(robot: ET.Element) -> None:
    # keep visuals, keep our relative mesh paths, and keep one body per instance even when welded
    mujoco = ET.SubElement(robot, "mujoco")
    ET.SubElement(mujoco, "compiler", discardvisual="false", strippath="false", fusestatic="false")


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, *, mesh=None) -> list[str]:
    """Write a triangle mesh as OBJ at ``path``; returns the names of the files written (beside ``path``).

    ``vertices`` (V, 3) and ``faces`` (F, 3) give the geometry; ``mesh`` (an ovow Mesh with
    the same vertex count), when given, gives the appearance: a texture goes to
    ``<stem>.mtl`` + ``<stem>.png``, vertex colours into the OBJ ``v x y z r g b`` lines.
    """
    import trimesh

    name = path.stem
    written = [path.name]
    if mesh is not None and mesh.texture is not None:
        from PIL import Image

        material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(np.asarray(mesh.texture)), name=name)
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(mesh.uv), material=material)
        tm = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
        text, extra = trimesh.exchange.obj.export_obj(
            tm, include_normals=False, include_texture=True, return_texture=True, mtl_name=f"{name}.mtl"
        )
        for fname, data in sorted(extra.items()):
            (path.parent / fname).write_bytes(data)
            written.append(fname)
    else:
        colours = None if mesh is None else mesh.vertex_colors
        tm = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
        text = trimesh.exchange.obj.export_obj(tm, include_normals=False, include_color=colours is not None)
    path.write_text(text, encoding="utf-8")
    return written


def _link(inst: Instance, name: str, props, mesh_files: dict) -> ET.Element:
    """The ``<link>`` of one instance; ``mesh_files`` maps "visual", "hulls" and maybe "texture" to relative paths."""
    link = ET.Element("link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_vec(props.com), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=_num(props.mass))
    inertia = props.inertia
    ET.SubElement(
        inertial,
        "inertia",
        ixx=_num(inertia[0, 0]),
        ixy=_num(inertia[0, 1]),
        ixz=_num(inertia[0, 2]),
        iyy=_num(inertia[1, 1]),
        iyz=_num(inertia[1, 2]),
        izz=_num(inertia[2, 2]),
    )
    visual = ET.SubElement(link, "visual", name=f"{name}_visual")
    ET.SubElement(visual, "origin", xyz="0 0 0", rpy="0 0 0")
    geometry = ET.SubElement(visual, "geometry")
    ET.SubElement(geometry, "mesh", filename=mesh_files["visual"])
    material = ET.SubElement(visual, "material", name=f"{name}_material")
    ET.SubElement(material, "color", rgba=format_rgba(base_rgba(inst.mesh)))
    if "texture" in mesh_files:
        ET.SubElement(material, "texture", filename=mesh_files["texture"])
    # pybullet's URDF extension for friction (other clients ignore the element)
    contact = ET.SubElement(link, "contact")
    ET.SubElement(contact, "lateral_friction", value=_num(inst.friction))
    for k, hull_file in enumerate(mesh_files["hulls"]):
        collision = ET.SubElement(link, "collision", name=f"{name}_hull_{k:03d}")
        ET.SubElement(collision, "origin", xyz="0 0 0", rpy="0 0 0")
        ET.SubElement(ET.SubElement(collision, "geometry"), "mesh", filename=hull_file)
    return link


def _write_xml(root: ET.Element, path: Path) -> None:
    tree = ET.ElementTree(root)
    ET.indent(tree, space="  ")
    with open(path, "wb") as fh:
        tree.write(fh, encoding="utf-8", xml_declaration=True)
        fh.write(b"\n")


def urdf_names(scene: Scene) -> dict[str, str]:
    """``{label: link name}``: sanitised, unique, and never one of :data:`RESERVED_NAMES`.

    The name is also the stem of the instance's files: ``<name>.urdf``,
    ``meshes/<name>_visual.obj`` (with ``.mtl`` / ``.png`` when textured) and
    ``meshes/<name>_hull_NNN.obj``; the two suffixes keep the files of different
    instances apart.
    """
    from ovow.export.names import unique_names_avoiding

    return unique_names_avoiding(scene.labels, RESERVED_NAMES)


def write_urdf(
    scene: Scene,
    folder: Path,
    hulls: dict,
    *,
    frame: int = 0,
    fix_static: bool = False,
) -> dict:
    """Write the URDF files of ``scene`` into the existing folder ``folder`` (not atomic: see :func:`to_urdf`).

    Parameters
    ----------
    scene : the scene; instance poses are (T, 4, 4) object-to-world, metres
    folder : output folder; ``scene.urdf``, ``<name>.urdf`` and ``meshes/`` are written in it
    hulls : ``{label: HullSet}`` from :func:`ovow.export.collision.scene_hulls`, object frame
    frame : video frame whose poses place the instances in ``scene.urdf`` (negative counts from the end)
    fix_static : fixed joints instead of floating ones for static instances

    Returns
    -------
    report : dict with ``files`` (relative paths written), ``names`` ({label: link name}),
        ``frame`` and ``warnings`` (list of str)
    """
    from ovow.errors import ExportError
    from ovow.export.inertia import mass_properties

    if not -scene.n_frames <= frame < scene.n_frames:
        raise ExportError(
            f"frame {frame} is out of range for a {scene.n_frames}-frame scene; pick 0..{scene.n_frames - 1}"
        )
    frame = frame % scene.n_frames
    missing = [label for label in scene.labels if label not in hulls]
    if missing:
        raise ExportError(
            f"no collision hulls for {missing}; compute them with ovow.export.collision.scene_hulls(scene)"
        )
    folder = Path(folder)
    mesh_dir = folder / MESH_DIR
    mesh_dir.mkdir(parents=True, exist_ok=True)
    names = urdf_names(scene)
    files: list[str] = []
    report_warnings: list[str] = []
    scene_robot = ET.Element("robot", name="scene")
    _mujoco_block(scene_robot)
    ET.SubElement(scene_robot, "link", name=WORLD_LINK)
    for inst in scene.instances:
        name = names[inst.label]
        if inst.motion == Motion.DEFORMABLE:
            report_warnings.append(
                f"{inst.label!r} is deformable; URDF cannot express deformation, so it is exported as a rigid body "
                "with its template mesh (use the USD or MJCF export for the deforming shape)"
            )
        written = _write_obj(mesh_dir / f"{name}_visual.obj", inst.mesh.vertices, inst.mesh.faces, mesh=inst.mesh)
        mesh_files = {"visual": f"{MESH_DIR}/{written[0]}", "hulls": []}
        textures = [f for f in written if f.endswith(".png")]
        if textures:
            mesh_files["texture"] = f"{MESH_DIR}/{textures[0]}"
        hull_set = hulls[inst.label]
        for k, (hv, hf) in enumerate(hull_set.hulls):
            hull_name = f"{name}_hull_{k:03d}"
            written += _write_obj(mesh_dir / f"{hull_name}.obj", np.asarray(hv, np.float64), np.asarray(hf, np.int64))
            mesh_files["hulls"].append(f"{MESH_DIR}/{hull_name}.obj")
        files += [f"{MESH_DIR}/{f}" for f in written]
        link = _link(inst, name, mass_properties(inst), mesh_files)

        robot = ET.Element("robot", name=name)
        _mujoco_block(robot)
        robot.append(link)
        _write_xml(robot, folder / f"{name}.urdf")
        files.append(f"{name}.urdf")

        scene_robot.append(link)
        fixed = fix_static and inst.motion == Motion.STATIC
        joint = ET.SubElement(scene_robot, "joint", name=f"{name}_joint", type="fixed" if fixed else "floating")
        _origin(joint, inst.poses[frame])
        ET.SubElement(joint, "parent", link=WORLD_LINK)
        ET.SubElement(joint, "child", link=name)
    _write_xml(scene_robot, folder / "scene.urdf")
    files.append("scene.urdf")
    return {"files": sorted(files), "names": dict(sorted(names.items())), "frame": frame, "warnings": report_warnings}


def to_urdf(
    scene: Scene,
    out,
    *,
    frame: int = 0,
    fix_static: bool = False,
    collision: str = "default",
    cache_dir=None,
    hulls: dict | None = None,
) -> Path:
    """Export ``scene`` as URDF into the new folder ``out`` (atomically) and return ``out/scene.urdf``.

    Parameters
    ----------
    scene : the scene to export
    out : folder to create (must not exist, or be empty)
    frame : video frame whose poses place the instances in ``scene.urdf``
    fix_static : weld static instances to the world instead of giving them floating joints
    collision : collision decomposition preset of :data:`ovow.export.collision.PRESETS`
    cache_dir : folder caching the decomposition (CoACD is slow); None for the user's default cache, False for none
    hulls : precomputed ``{label: HullSet}``; skips the decomposition

    ``out/export_report.json`` records the names used and every warning.
    """
    from ovow.export import export_one

    def write(tmp, hulls, cache):
        return write_urdf(scene, tmp, hulls, frame=frame, fix_static=fix_static)

    return export_one(scene, out, "urdf", write, collision=collision, cache_dir=cache_dir, hulls=hulls) / "scene.urdf"
