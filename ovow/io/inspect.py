"""Human-readable summaries of scenes and input sequences (``ovow inspect``)."""

from __future__ import annotations

import numpy as np

from ovow.scene import Scene


def _fmt_list(values) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


def describe_scene(scene: Scene) -> str:
    """Multi-line summary: instances, motion classes, counts, watertightness, camera, ground, meta."""
    cam = scene.camera
    moving_camera = bool(np.abs(cam.world_to_camera - cam.world_to_camera[:1]).max() > 1e-9)
    K = cam.K[0]
    lines = [
        f"scene: {len(scene.instances)} instance(s), {scene.n_frames} frame(s) at {scene.fps:g} fps "
        f"({scene.n_frames / scene.fps:.2f} s)",
        f"camera: {cam.width}x{cam.height}, fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}, "
        f"{'moving' if moving_camera else 'static'}",
        f"ground: normal {_fmt_list(scene.ground.normal)} offset {scene.ground.offset:.4f}"
        f"{' (gravity aligned: z = 0, +Z up)' if scene.ground.is_aligned else ' (not aligned: run `ovow assemble`)'}",
        f"lighting: environment map {'%dx%d' % scene.lighting.environment.shape[1::-1] if scene.lighting.environment is not None else 'none'}",
    ]
    if scene.instances:
        lines.append(f"scene diagonal: {scene.diagonal:.3f} m")
        header = f"  {'label':<24} {'motion':<10} {'verts':>7} {'faces':>7} {'watertight':>10} {'mass kg':>8}  size (cm)"
        lines += ["instances:", header]
        for inst in scene.instances:
            ext = np.ptp(inst.mesh.vertices, axis=0) * 100
            lines.append(
                f"  {inst.label[:24]:<24} {inst.motion.value:<10} {len(inst.mesh.vertices):>7} {len(inst.mesh.faces):>7} "
                f"{'yes' if inst.mesh.watertight else 'NO':>10} {inst.effective_mass():>8.3f}  "
                f"{ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f}"
            )
    else:
        lines.append("instances: none")
    problems = scene.validate()
    if problems:
        lines.append("problems:")
        lines += [f"  - {p}" for p in problems]
    for key, value in scene.meta.items():
        lines += _describe_meta(key, value)
    return "\n".join(lines)


def _describe_meta(key: str, value, indent: int = 0) -> list[str]:
    pad = "  " * indent
    if hasattr(value, "items"):
        out = [f"{pad}{key}:"]
        for k, v in value.items():
            out += _describe_meta(k, v, indent + 1)
        return out
    if isinstance(value, tuple) and len(value) > 8:
        return [f"{pad}{key}: [{len(value)} items]"]
    return [f"{pad}{key}: {value}"]
