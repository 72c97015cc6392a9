"""Pictures of a scene: the reconstruction rendered from the input cameras beside the input frames.

``ovow preview SCENE`` renders the exported MuJoCo model (the same
:func:`ovow.export.mjcf.build_spec` that ``ovow export`` writes), frame by frame at the
video's keyframes, through the video camera with the input intrinsics, and writes a
PNG contact sheet or an MP4. Rendering is headless (EGL, else OSMesa; see
:mod:`ovow._mujoco`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ovow.errors import OvowError
from ovow.io.atomic import atomic_file
from ovow.progress import progress
from ovow.scene import Scene

#: width (pixels) of one tile of a contact sheet
TILE_WIDTH = 320


def _set_intrinsics(model, cam_id: int, K: np.ndarray, width: int, height: int) -> None:
    """Give the MuJoCo camera frame t's pinhole K (the export holds the anchor frame's; a zoom changes it)."""
    from ovow.export.mjcf import camera_intrinsic

    model.cam_intrinsic[cam_id] = camera_intrinsic(K, width, height)


def render_frames(
    scene: Scene,
    frames: Sequence[int],
    *,
    hulls: dict | None = None,
    collision: str = "fast",
    segmentation: bool = False,
) -> list[np.ndarray]:
    """RGB images (H, W, 3) uint8 of the scene seen from its own camera at each of ``frames``.

    Images have the input's size. With ``segmentation`` the images are (H, W) int32
    instance ids instead: 1 + the instance's index, 0 for the ground and background.
    """
    from ovow._mujoco import import_mujoco, make_renderer
    from ovow.export.mjcf import body_names, load_mujoco

    mujoco = import_mujoco(render=True)
    model, data = load_mujoco(scene, hulls=hulls, collision=collision)
    width, height = scene.camera.width, scene.camera.height
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "video")
    body_to_instance = np.zeros(model.nbody, np.int32)
    names = body_names(scene)  # ordered by label, not by instance
    for index, label in enumerate(scene.labels):
        body_to_instance[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, names[label])] = index + 1
    if cam_id < 0:
        raise OvowError("the MuJoCo model has no 'video' camera; re-export the scene with this ovow")
    images = []
    with make_renderer(model, height, width) as renderer:
        if segmentation:
            renderer.enable_segmentation_rendering()
        for t in progress(frames, "rendering preview", total=len(frames)):
            _set_intrinsics(model, cam_id, scene.camera.K[t], width, height)
            mujoco.mj_resetDataKeyframe(model, data, int(t))
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam_id)
            out = renderer.render()
            if segmentation:
                obj_id, obj_type = out[..., 0], out[..., 1]
                geom = (obj_id >= 0) & (obj_type == mujoco.mjtObj.mjOBJ_GEOM)
                images.append(np.where(geom, body_to_instance[model.geom_bodyid[np.maximum(obj_id, 0)]], 0))
            else:
                images.append(out.copy())
    return images


def _tile(image: np.ndarray, width: int) -> np.ndarray:
    import cv2

    h = round(image.shape[0] * width / image.shape[1])
    return cv2.resize(image, (width, h), interpolation=cv2.INTER_AREA)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = image.copy()
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(out, (0, 0), (w + 10, h + 10), (0, 0, 0), -1)
    cv2.putText(out, text, (5, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(inputs: Sequence[np.ndarray | None], renders: Sequence[np.ndarray], frames: Sequence[int]) -> list[np.ndarray]:
    """One row per frame: the input frame (or a blank) | the rendered reconstruction."""
    rows = []
    for image, render, t in zip(inputs, renders, frames):
        right = _label(_tile(render, TILE_WIDTH), f"ovow, frame {t}")
        left = np.zeros_like(right) if image is None else _label(_tile(image, TILE_WIDTH), f"input, frame {t}")
        left = left[: right.shape[0]] if left.shape[0] >= right.shape[0] else np.pad(left, ((0, right.shape[0] - left.shape[0]), (0, 0), (0, 0)))
        rows.append(np.concatenate([left, right], axis=1))
    return rows


def write_png(path: Path, rows: Sequence[np.ndarray]) -> Path:
    """Stack ``rows`` (RGB) vertically into one PNG (atomically)."""
    import cv2

    sheet = np.concatenate(list(rows), axis=0)
    with atomic_file(path) as tmp:
        if not cv2.imwrite(str(tmp), sheet[:, :, ::-1]):  # tmp keeps the .png suffix
            raise OvowError(f"could not write {path}")
    return Path(path)


def write_mp4(path: Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Encode RGB ``frames`` as an MP4 (mp4v, OpenCV's bundled FFmpeg), atomically."""
    import cv2

    h, w = frames[0].shape[:2]
    with atomic_file(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not writer.isOpened():
            raise OvowError(f"OpenCV cannot write MP4 files here; write a PNG instead: ovow preview ... -o {Path(path).with_suffix('.png')}")
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
        writer.release()
    return Path(path)


def preview(
    scene: Scene,
    out: str | Path,
    *,
    sequence=None,
    n_frames: int = 4,
    hulls: dict | None = None,
) -> Path:
    """Write ``out`` (.png contact sheet of ``n_frames`` frames, or .mp4 of all frames).

    ``sequence`` (an input :class:`ovow.io.sequence.Sequence`) puts the input frames on
    the left; without it the left column is blank.
    """
    out = Path(out)
    if out.suffix.lower() not in (".png", ".mp4"):
        raise OvowError(f"preview output must end in .png or .mp4, got {out.name!r}")
    if sequence is not None and len(sequence) != scene.n_frames:
        raise OvowError(
            f"the input has {len(sequence)} frames but the scene {scene.n_frames}; pass the same --frames as for recon"
        )
    if out.suffix.lower() == ".mp4":
        frames = list(range(scene.n_frames))
    else:
        frames = sorted({int(round(x)) for x in np.linspace(0, scene.n_frames - 1, min(n_frames, scene.n_frames))})
    renders = render_frames(scene, frames, hulls=hulls)
    inputs = [None if sequence is None else sequence[t].color for t in frames]
    rows = side_by_side(inputs, renders, frames)
    if out.suffix.lower() == ".mp4":
        return write_mp4(out, rows, scene.fps)
    return write_png(out, rows)
