"""Image files as arrays: colour (uint8 RGB), depth (float32 metres), instance masks (int32).

Every reader raises :class:`~ovow.errors.InputError` naming the file it could not use and
saying what the file must be. OpenCV is imported on first use.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ovow.errors import InputError, require

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_EXTS = (".png", ".tif", ".tiff", ".exr")


def import_cv2():
    """The ``cv2`` module, or a MissingDependencyError naming the pip package."""
    # OpenCV reads EXR only when this is set before its first import
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    return require("cv2", "reading images and video", "opencv-python-headless")


def _natural_key(path: Path):
    # "frame2" before "frame10", as a person numbering files without zero padding means
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def list_images(folder: Path, exts: tuple[str, ...]) -> list[Path]:
    """Files of ``folder`` whose suffix is in ``exts`` (any case), in natural name order."""
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts), key=_natural_key)


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file; InputError naming the file when it cannot be read."""
    img = import_cv2().imread(str(path), import_cv2().IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read frame {path}: not an image OpenCV can decode, or the file is corrupt")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_depth(path: Path, scale: float | None, default_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a depth image: 16-bit integers times ``scale`` (default
    ``default_scale``), or float images taken as metres (times ``scale`` when given);
    non-finite and negative readings become 0 (no reading)."""
    cv2 = import_cv2()
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"cannot read depth frame {path}: not an image OpenCV can decode, or the file is corrupt")
    if raw.ndim != 2:
        raise InputError(f"depth frame {path} has {raw.shape[2]} channels; depth must be a single-channel image")
    if raw.dtype == np.uint8:
        raise InputError(
            f"depth frame {path} is 8-bit; depth must be a 16-bit PNG in millimetres (0 = no reading), "
            "as 8 bits cannot hold metric depth. Re-export the depth as uint16"
        )
    if raw.dtype.kind == "f":
        depth = raw.astype(np.float32) * np.float32(scale if scale is not None else 1.0)
    else:
        depth = raw.astype(np.float32) * np.float32(scale if scale is not None else default_scale)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_mask(path: Path) -> np.ndarray:
    """(H, W) int32 instance ids from a mask image (8/16-bit; grey RGB is accepted)."""
    raw = import_cv2().imread(str(path), import_cv2().IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"cannot read mask {path}: not an image OpenCV can decode, or the file is corrupt")
    if raw.ndim == 3:
        if not (raw == raw[:, :, :1]).all():
            raise InputError(f"mask {path} is a colour image; masks must be single-channel instance-id PNGs (0 = background)")
        raw = raw[:, :, 0]
    if raw.dtype.kind not in "ui":
        raise InputError(f"mask {path} has {raw.dtype} pixels; masks must hold integer instance ids")
    return raw.astype(np.int32)


def pair_files(colors: list[Path], others: list[Path], what: str, folder: Path) -> list[Path]:
    """Files of ``others`` matching ``colors``: by name stem; in order only when no stem is
    shared (another naming scheme) and the counts agree, as partly shared names mean a gap."""
    by_stem = {p.stem: p for p in others}
    shared = sum(c.stem in by_stem for c in colors)
    if len(others) == len(colors) and shared in (0, len(colors)):
        return [by_stem[c.stem] for c in colors] if shared else others
    missing = next((c for c in colors if c.stem not in by_stem), None)
    extra = next((o for o in others if o.stem not in {c.stem for c in colors}), None)
    which = f"colour frame {missing.name} has no {what} file" if missing else f"{what} file {extra.name} has no colour frame"
    counts = (f"{len(colors)} colour frames but {len(others)} {what} files" if len(others) != len(colors)
              else f"colour frame and {what} file names do not match")
    raise InputError(f"{counts} in {folder}: {which}; give one {what} file per colour frame, named like it")


def check_size(arr: np.ndarray, width: int, height: int, path: Path, what: str) -> None:
    """InputError naming ``path`` unless ``arr`` is (height, width, ...)."""
    if arr.shape[:2] != (height, width):
        raise InputError(
            f"{what} {path} is {arr.shape[1]}x{arr.shape[0]} but the colour frames are {width}x{height}; "
            "all frames must have the size of the first colour frame"
        )
