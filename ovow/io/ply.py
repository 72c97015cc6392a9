"""Binary PLY with float64 vertices, exactly round-tripped (trimesh writes float32).

Written as ``binary_little_endian``: vertex ``x y z`` double, optional ``red green blue
alpha`` uchar, optional ``s t`` double texture coordinates; faces as a uchar-counted
int list. Any PLY reader (trimesh, Open3D, MeshLab, Blender) opens these files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ovow.errors import BundleError

#: refuse headers that claim more than this many elements (a hostile or corrupt file)
MAX_ELEMENTS = 50_000_000


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None, uv: np.ndarray | None = None) -> bytes:
    """Encode a mesh; ``vertices (V, 3)``, ``faces (F, 3)``, ``colors (V, 4) uint8``, ``uv (V, 2)``."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    if uv is not None:
        fields += [("s", "<f8"), ("t", "<f8")]
    vert = np.zeros(len(vertices), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = vertices[:, k]
    if colors is not None:
        for k, name in enumerate(("red", "green", "blue", "alpha")):
            vert[name] = colors[:, k]
    if uv is not None:
        vert["s"], vert["t"] = uv[:, 0], uv[:, 1]
    face = np.zeros(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces
    types = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by ovow", f"element vertex {len(vertices)}"]
    header += [f"property {types[t]} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_ply(path: Path, vertices, faces, colors=None, uv=None) -> None:
    Path(path).write_bytes(ply_bytes(vertices, faces, colors, uv))


def read_ply(path: Path) -> dict[str, np.ndarray | None]:
    """Read a PLY written by :func:`write_ply`. Returns vertices, faces, colors, uv."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BundleError(f"cannot read mesh file {path}: {exc.strerror}") from exc
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise BundleError(f"mesh file {path} is not a PLY file (no 'ply' / 'end_header'); the bundle is corrupt")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise BundleError(f"mesh file {path}: only binary_little_endian PLY written by ovow is read")
    counts: dict[str, int] = {}
    props: dict[str, list[tuple[str, str]]] = {}
    current = None
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"] and len(parts) == 3:
            current = parts[1]
            try:
                counts[current] = int(parts[2])
            except ValueError:
                raise BundleError(f"mesh file {path}: bad element line {line!r}") from None
            props[current] = []
        elif parts[:1] == ["property"] and current is not None:
            props[current].append((parts[-1], " ".join(parts[1:-1])))
    if set(counts) != {"vertex", "face"} or any(not 0 <= n <= MAX_ELEMENTS for n in counts.values()):
        raise BundleError(f"mesh file {path}: expected vertex and face elements with sane counts, got {counts}")
    dtypes = {"double": "<f8", "uchar": "u1"}
    try:
        vdtype = np.dtype([(n, dtypes[t]) for n, t in props["vertex"]])
    except KeyError:
        raise BundleError(f"mesh file {path}: unsupported vertex property types {props['vertex']}") from None
    if props["face"] != [("vertex_indices", "list uchar int")]:
        raise BundleError(f"mesh file {path}: faces must be 'list uchar int vertex_indices'")
    fdtype = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
    body = data[end + len(b"end_header\n"):]
    need = counts["vertex"] * vdtype.itemsize + counts["face"] * fdtype.itemsize
    if len(body) != need:
        raise BundleError(f"mesh file {path} is truncated or padded ({len(body)} bytes of data, header says {need})")
    vert = np.frombuffer(body, vdtype, counts["vertex"])
    face = np.frombuffer(body, fdtype, counts["face"], offset=counts["vertex"] * vdtype.itemsize)
    if (face["n"] != 3).any():
        raise BundleError(f"mesh file {path}: only triangles are supported")
    names = vdtype.names
    colors = np.stack([vert[c] for c in ("red", "green", "blue", "alpha")], axis=1) if "red" in names else None
    uv = np.stack([vert["s"], vert["t"]], axis=1) if "s" in names else None
    return {
        "vertices": np.stack([vert["x"], vert["y"], vert["z"]], axis=1),
        "faces": face["idx"].astype(np.int64),
        "colors": colors,
        "uv": uv,
    }
