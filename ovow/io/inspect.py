"""Human-readable summaries of scenes and input sequences (``ovow inspect``)."""

from __future__ import annotations

import numpy as np

from ovow.scene import Scene


def _fmt_list(values) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


def _fmt_env(env) -> str:
    return "none" if env is None else f"{env.shape[1]}x{env.shape[0]}"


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
        f"lighting: environment map {_fmt_env(scene.lighting.environment)}",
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


#: at most this many frames are decoded to summarise depth and masks (fast on long videos)
DESCRIBE_SAMPLES = 10


def describe_sequence(seq) -> str:
    """Multi-line summary of an input :class:`ovow.io.sequence.Sequence`: kind, source, frames,
    size, fps, K, depth range (min / median / max of valid readings, metres) and invalid
    fraction, masks and instance ids, over at most :data:`DESCRIBE_SAMPLES` evenly spaced frames."""
    n = len(seq)
    lines = [
        f"input: {seq.kind} {seq.source}",
        f"frames: {n} at {seq.fps:g} fps ({n / seq.fps:.2f} s), {seq.width}x{seq.height}",
    ]
    if seq.K is None:
        lines.append("K: none (RGB-only; pass --intrinsics fx,fy,cx,cy, or reconstruction assumes a field of view)")
    else:
        K = seq.K
        lines.append(f"K: fx={K[0, 0]:.3f} fy={K[1, 1]:.3f} cx={K[0, 2]:.3f} cy={K[1, 2]:.3f}")
    picks = np.unique(np.linspace(0, n - 1, min(n, DESCRIBE_SAMPLES)).round().astype(int))
    valid, invalid, total, ids = [], 0, 0, set()
    for t in picks:
        frame = seq[int(t)]
        if frame.depth is not None:
            good = frame.depth > 0
            valid.append(frame.depth[good])
            invalid += int((~good).sum())
            total += good.size
        if frame.mask is not None:
            ids.update(int(i) for i in np.unique(frame.mask) if i != 0)
    sampled = f"over {len(picks)} sampled frame(s)" if len(picks) < n else f"over all {n} frame(s)"
    if not seq.has_depth:
        lines.append("depth: none (RGB-only input)")
    else:
        values = np.concatenate(valid) if valid else np.zeros(0, np.float32)
        if values.size:
            lines.append(
                f"depth: {values.min():.3f} / {np.median(values):.3f} / {values.max():.3f} m (min / median / max), "
                f"{invalid / max(total, 1):.1%} invalid, {sampled}"
            )
        else:
            lines.append(f"depth: no valid reading ({sampled}); check the depth files and --depth-scale")
    if seq.has_masks:
        lines.append(f"masks: yes, {len(ids)} instance id(s) {sorted(ids)[:20]} {sampled}")
    else:
        lines.append("masks: none")
    lines += [f"note: {note}" for note in seq.notes]
    return "\n".join(lines)
