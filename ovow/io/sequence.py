"""Input sequences: RGB-D folders, TUM RGB-D, video files, image folders, single images.

:func:`open_sequence` looks at a path and returns a :class:`Sequence`, which reads
frames lazily (only the frame asked for is decoded). Every kind yields the same
:class:`Frame`: colour ``(H, W, 3) uint8`` RGB, depth ``(H, W) float32`` metres (0 where
there is no reading, never NaN) or None for RGB-only input, optional instance masks.

Layouts read (see DESIGN.md):

- ``rgbd-dir``: ``rgb/`` + ``depth/`` (16-bit PNG, millimetres) + optional ``masks/``,
  ``cam_K.txt`` (3x3 row-major), optional ``meta.json`` ``{"fps", "depth_scale"}``.
- ``tum``: ``rgb.txt`` / ``depth.txt`` ("timestamp path" lines), depth factor 5000; each
  colour frame takes the nearest depth frame within :data:`TUM_MAX_DT`.
- ``video``: a file OpenCV can decode (``.mp4``, ``.avi``, ``.mov``, ...), RGB only.
- ``images``: a folder of colour images (natural name order), RGB only; ``image``: one file.

RGB-only input has ``K = None`` unless ``intrinsics`` is given; choosing a default field
of view (or estimating it) is the reconstruction's job, not the reader's.
"""

from __future__ import annotations

import copy
import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovow.errors import InputError
from ovow.io.images import (
    DEPTH_EXTS,
    IMAGE_EXTS,
    check_size,
    import_cv2,
    list_images,
    pair_files,
    read_color,
    read_depth,
    read_mask,
)

log = logging.getLogger(__name__)

#: metres per unit of a 16-bit depth PNG in an RGB-D folder (millimetres)
RGBD_DEPTH_SCALE = 0.001
#: metres per unit of TUM RGB-D depth PNGs (depth factor 5000)
TUM_DEPTH_SCALE = 1.0 / 5000.0
#: longest gap (s) between a TUM colour frame and the depth frame associated with it
TUM_MAX_DT = 0.02
#: frame rate assumed when the input does not say (image folders without meta.json)
DEFAULT_FPS = 30.0
#: intrinsics of the TUM Freiburg cameras (fx, fy, cx, cy), offered in the error message
TUM_INTRINSICS = {
    "fr1": "517.3,516.5,318.6,255.3",
    "fr2": "520.9,521.0,325.1,249.7",
    "fr3": "535.4,539.2,320.1,247.6",
}
#: a video jump longer than this many frames seeks instead of decoding every frame on the way
VIDEO_SEEK_MIN = 30
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of an input sequence.

    Attributes
    ----------
    index : position in the sequence (0 .. len - 1)
    color : (H, W, 3) uint8 RGB
    depth : (H, W) float32 metres, 0.0 where there is no reading (never NaN); None for RGB-only input
    mask : (H, W) int32 instance ids, 0 = background; None when the input has no masks
    timestamp : seconds since the first frame of the source
    """

    index: int
    color: np.ndarray
    depth: np.ndarray | None
    mask: np.ndarray | None
    timestamp: float


class Sequence:
    """A lazily read input sequence. Subclasses implement :meth:`_read` for source frame ``j``.

    Attributes
    ----------
    K : (3, 3) float64 intrinsics, or None for RGB-only input given no intrinsics
    fps : frames per second
    width, height : frame size in pixels
    kind : "rgbd-dir" | "tum" | "video" | "images" | "image" | "arrays"
    source : the path read (or a description for in-memory input)
    has_depth, has_masks : whether frames carry depth / instance masks
    notes : things the reader decided that a user should know (e.g. dropped frames)
    """

    kind = ""

    def __init__(self, *, n_frames: int, width: int, height: int, fps: float, K: np.ndarray | None,
                 source: str, has_depth: bool, has_masks: bool, notes: tuple[str, ...] = ()):
        self.width, self.height = int(width), int(height)
        self.fps = float(fps)
        self.K = None if K is None else _check_K(K, source)
        self.source = source
        self.has_depth, self.has_masks = has_depth, has_masks
        self.notes = tuple(notes)
        self._frames = range(n_frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, t: int) -> Frame:
        n = len(self._frames)
        if not isinstance(t, (int, np.integer)) or isinstance(t, bool):
            raise TypeError(f"frame index must be an integer, got {type(t).__name__}; use .subset() for slices")
        if not -n <= t < n:
            raise IndexError(f"frame {t} out of range for a {n}-frame sequence")
        t = int(t) % n
        color, depth, mask, timestamp = self._read(self._frames[t])
        return Frame(t, color, depth, mask, float(timestamp))

    def __iter__(self) -> Iterator[Frame]:
        for t in range(len(self)):
            yield self[t]

    def subset(self, frames: slice | str) -> Sequence:
        """The frames selected by ``frames`` (a slice, or an ``"a:b:step"`` string), still lazy."""
        sl = parse_frames(frames)
        out = copy.copy(self)
        out._frames = self._frames[sl]
        if not len(out._frames):
            raise InputError(f"frames '{_fmt_slice(sl)}' selects no frames of the {len(self)} in {self.source}")
        return out

    def _read(self, j: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, float]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.kind} {self.source!r}: {len(self)} frames {self.width}x{self.height}>"


# --------------------------------------------------------------------------- options


def parse_frames(frames: slice | str | None) -> slice:
    """A slice from ``frames``: a slice, ``"a:b:step"`` (parts optional), or None for all."""
    if frames is None:
        return slice(None)
    if isinstance(frames, slice):
        return frames
    if isinstance(frames, str):
        parts = frames.strip().split(":")
        try:
            if 2 <= len(parts) <= 3:
                nums = [int(p) if p.strip() else None for p in parts]
                if len(nums) == 3 and nums[2] == 0:
                    raise ValueError
                return slice(*nums)
        except ValueError:
            pass
    raise InputError(f"frames must be a slice or an 'a:b:step' string such as '0:100:2' or '10:', got {frames!r}")


def _fmt_slice(sl: slice) -> str:
    parts = (sl.start, sl.stop) if sl.step is None else (sl.start, sl.stop, sl.step)
    return ":".join("" if v is None else str(v) for v in parts)


def _check_K(K, source: str) -> np.ndarray:
    K = np.array(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(f"intrinsics for {source} must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9:
        raise InputError(
            f"intrinsics for {source} are not a pinhole K (need fx, fy > 0 and last row 0 0 1): {K.tolist()}"
        )
    K.setflags(write=False)
    return K


def _read_K_file(path: Path) -> np.ndarray:
    try:
        values = [float(v) for v in path.read_text(encoding="utf-8").split()]
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot read intrinsics file {path} ({exc}); it must hold 9 numbers, 3x3 row-major") from exc
    if len(values) != 9:
        raise InputError(f"intrinsics file {path} holds {len(values)} numbers; it must hold 9 (3x3 row-major)")
    return _check_K(np.reshape(values, (3, 3)), str(path))


def parse_intrinsics(intrinsics) -> np.ndarray | None:
    """(3, 3) K from ``"fx,fy,cx,cy"``, a path to a cam_K.txt, a (3, 3) array or (fx, fy, cx, cy); None passes."""
    if intrinsics is None:
        return None
    if isinstance(intrinsics, (str, os.PathLike)):
        text = str(intrinsics).strip()
        if "," in text and not Path(text).is_file():
            try:
                values = [float(v) for v in text.split(",")]
            except ValueError:
                values = []
            if len(values) != 4:
                raise InputError(f"--intrinsics {text!r}: expected four numbers 'fx,fy,cx,cy', e.g. 525,525,319.5,239.5")
            fx, fy, cx, cy = values
            return _check_K([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "--intrinsics")
        path = Path(text)
        if not path.is_file():
            raise InputError(f"--intrinsics {text!r} is neither 'fx,fy,cx,cy' nor an existing cam_K.txt file")
        return _read_K_file(path)
    arr = np.asarray(intrinsics, dtype=np.float64)
    if arr.shape == (4,):
        fx, fy, cx, cy = arr
        arr = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    return _check_K(arr, "intrinsics")


def _check_scale(depth_scale) -> float | None:
    if depth_scale is None:
        return None
    scale = float(depth_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"depth_scale must be a positive number of metres per depth unit, got {depth_scale!r}")
    return scale


def _read_meta(root: Path) -> dict:
    path = root / "meta.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); fix it or remove it") from exc
    if not isinstance(meta, dict):
        raise InputError(f"{path} must hold a JSON object such as {{\"fps\": 30, \"depth_scale\": 0.001}}")
    for key in ("fps", "depth_scale"):
        value = meta.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
            raise InputError(f"{path}: {key} must be a positive number, got {value!r}")
    return meta


class _FileSequence(Sequence):
    """Frames from image files: colour, optional depth and masks, one file each per frame."""

    def __init__(self, kind: str, source: Path, colors: list[Path], depths: list[Path] | None,
                 masks: list[Path] | None, timestamps: np.ndarray, fps: float, K, *,
                 depth_scale: float | None, default_scale: float, notes: tuple[str, ...] = ()):
        self.kind = kind
        self._colors, self._depths, self._masks = colors, depths, masks
        self._timestamps = timestamps
        self._scale, self._default_scale = depth_scale, default_scale
        first = read_color(colors[0])
        super().__init__(n_frames=len(colors), width=first.shape[1], height=first.shape[0], fps=fps, K=K,
                         source=str(source), has_depth=depths is not None, has_masks=masks is not None, notes=notes)
        # read the first depth and mask now, so a wrong format or size fails at open, not mid-run
        self._read(0)

    def _read(self, j: int):
        color = read_color(self._colors[j])
        check_size(color, self.width, self.height, self._colors[j], "colour frame")
        depth = mask = None
        if self._depths is not None:
            depth = read_depth(self._depths[j], self._scale, self._default_scale)
            check_size(depth, self.width, self.height, self._depths[j], "depth frame")
        if self._masks is not None:
            mask = read_mask(self._masks[j])
            check_size(mask, self.width, self.height, self._masks[j], "mask")
        return color, depth, mask, self._timestamps[j]


def _mask_files(masks, default: Path | None, colors: list[Path]) -> list[Path] | None:
    if masks is False:  # the caller asked to ignore any masks the input has
        return None
    folder = Path(masks) if masks is not None else default
    if folder is None or (masks is None and not folder.is_dir()):
        return None
    if not folder.is_dir():
        raise InputError(f"masks folder {folder} does not exist; give a folder of instance-id PNGs")
    files = list_images(folder, IMAGE_EXTS)
    if not files:
        raise InputError(f"masks folder {folder} holds no mask images (expected one .png per colour frame)")
    return pair_files(colors, files, "mask", folder)


# --------------------------------------------------------------------------- readers


def _open_rgbd_dir(root: Path, K, depth_scale, masks) -> Sequence:
    meta = _read_meta(root)
    colors = list_images(root / "rgb", IMAGE_EXTS)
    if not colors:
        raise InputError(f"{root / 'rgb'} holds no colour frames (expected 000000.png, 000001.png, ... or .jpg)")
    fps = float(meta.get("fps", DEFAULT_FPS))
    timestamps = np.arange(len(colors)) / fps
    mask_files = _mask_files(masks, root / "masks", colors)
    if K is None and (root / "cam_K.txt").is_file():
        K = _read_K_file(root / "cam_K.txt")
    if not (root / "depth").is_dir():
        # a folder of colour frames only: RGB-only input, intrinsics optional
        return _FileSequence("images", root, colors, None, mask_files, timestamps, fps, K,
                             depth_scale=None, default_scale=1.0, notes=("no depth/ folder: RGB-only input",))
    if K is None:
        raise InputError(
            f"{root / 'cam_K.txt'} is missing: write the 3x3 intrinsics there (row-major), "
            "or pass --intrinsics fx,fy,cx,cy (Python: intrinsics='fx,fy,cx,cy')"
        )
    depth_files = list_images(root / "depth", DEPTH_EXTS)
    if not depth_files:
        raise InputError(f"{root / 'depth'} holds no depth frames (expected 16-bit PNGs named like the rgb/ frames)")
    depth_files = pair_files(colors, depth_files, "depth", root / "depth")
    scale = depth_scale if depth_scale is not None else meta.get("depth_scale")
    return _FileSequence("rgbd-dir", root, colors, depth_files, mask_files, timestamps, fps, K,
                         depth_scale=None if scale is None else float(scale), default_scale=RGBD_DEPTH_SCALE)


def _read_tum_list(path: Path) -> tuple[np.ndarray, list[Path]]:
    stamps, files = [], []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path} ({exc})") from exc
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            stamp = float(parts[0])
            rel = parts[1]
        except (ValueError, IndexError):
            raise InputError(f"{path} line {number}: expected 'timestamp filename', got {line!r}") from None
        stamps.append(stamp)
        files.append(path.parent / rel)
    if not files:
        raise InputError(f"{path} lists no frames (expected lines 'timestamp rgb/<timestamp>.png')")
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], [files[i] for i in order]


def _open_tum(root: Path, K, depth_scale, masks) -> Sequence:
    rgb_t, rgb_files = _read_tum_list(root / "rgb.txt")
    depth_t, depth_files = _read_tum_list(root / "depth.txt")
    # nearest depth timestamp for every colour frame (as TUM's associate.py), at most TUM_MAX_DT away
    idx = np.searchsorted(depth_t, rgb_t)
    lo, hi = np.clip(idx - 1, 0, len(depth_t) - 1), np.clip(idx, 0, len(depth_t) - 1)
    nearest = np.where(np.abs(depth_t[lo] - rgb_t) <= np.abs(depth_t[hi] - rgb_t), lo, hi)
    keep = np.abs(depth_t[nearest] - rgb_t) <= TUM_MAX_DT
    if not keep.any():
        raise InputError(
            f"no colour frame of {root / 'rgb.txt'} has a depth frame in {root / 'depth.txt'} within "
            f"{TUM_MAX_DT} s; check that both lists come from the same recording"
        )
    notes = []
    dropped = int((~keep).sum())
    if dropped:
        notes.append(f"dropped {dropped} of {len(rgb_t)} colour frames with no depth frame within {TUM_MAX_DT} s")
        log.warning("%s: %s", root, notes[-1])
    colors = [f for f, k in zip(rgb_files, keep) if k]
    depths = [depth_files[i] for i in nearest[keep]]
    stamps = rgb_t[keep]
    if K is None and (root / "cam_K.txt").is_file():
        K = _read_K_file(root / "cam_K.txt")
    if K is None:
        named = ", ".join(f"{k}: --intrinsics {v}" for k, v in TUM_INTRINSICS.items())
        raise InputError(
            f"{root} is a TUM RGB-D sequence, which carries no intrinsics; pass the camera's with "
            f"--intrinsics fx,fy,cx,cy (Freiburg defaults: {named})"
        )
    gap = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
    fps = 1.0 / gap if gap > 0 else DEFAULT_FPS
    return _FileSequence("tum", root, colors, depths, _mask_files(masks, None, colors), stamps - stamps[0], fps, K,
                         depth_scale=depth_scale, default_scale=TUM_DEPTH_SCALE, notes=tuple(notes))


class _VideoReader:
    """An open capture shared by a video sequence and its subsets: reads forward, seeks for
    jumps (backwards, or more than :data:`VIDEO_SEEK_MIN` frames ahead), and decodes from the
    start when the backend cannot seek."""

    def __init__(self, path: Path):
        self.path = path
        self.cap = None
        self.pos = 0

    def _open(self):
        cv2 = import_cv2()
        if self.cap is not None:
            self.cap.release()
        self.cap = cv2.VideoCapture(str(self.path))
        self.pos = 0
        if not self.cap.isOpened():
            raise InputError(f"cannot open video {self.path}: OpenCV has no decoder for it, or the file is corrupt")

    def read(self, j: int) -> np.ndarray:
        cv2 = import_cv2()
        if self.cap is None:
            self._open()
        if j < self.pos or j - self.pos > VIDEO_SEEK_MIN:
            if self.cap.set(cv2.CAP_PROP_POS_FRAMES, j) and int(self.cap.get(cv2.CAP_PROP_POS_FRAMES)) == j:
                self.pos = j
            else:  # no (verifiable) seek: the position is unknown now, decode from the start
                self._open()
        while self.pos < j:  # grab decodes without converting: the cheapest way forward
            if not self.cap.grab():
                break
            self.pos += 1
        ok, img = self.cap.read() if self.pos == j else (False, None)
        if not ok or img is None:
            self.cap.release()
            self.cap = None
            raise InputError(f"cannot decode frame {j} of video {self.path}; the file may be truncated or corrupt")
        self.pos += 1
        return np.ascontiguousarray(img[:, :, ::-1])


class _VideoSequence(Sequence):
    kind = "video"

    def __init__(self, path: Path, K, masks):
        cv2 = import_cv2()
        self._video = _VideoReader(path)
        self._video._open()
        cap = self._video.cap
        fps = cap.get(cv2.CAP_PROP_FPS)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        first = self._video.read(0)
        notes = []
        if not np.isfinite(fps) or fps <= 0:
            fps = DEFAULT_FPS
            notes.append(f"the container gives no frame rate; assuming {DEFAULT_FPS:g} fps")
        if n <= 0:  # some containers give no frame count: count by decoding once
            n = 1
            while cap.grab():
                n += 1
            cap.release()
            self._video.cap = None
        self._masks = None
        if masks is not None and masks is not False:
            folder = Path(masks)
            self._masks = list_images(folder, IMAGE_EXTS) if folder.is_dir() else []
            if len(self._masks) != n:
                raise InputError(
                    f"masks folder {folder} holds {len(self._masks)} mask images but video {path} has {n} frames; "
                    "give one instance-id PNG per video frame"
                )
        super().__init__(n_frames=n, width=first.shape[1], height=first.shape[0], fps=fps, K=K, source=str(path),
                         has_depth=False, has_masks=self._masks is not None, notes=tuple(notes))

    def _read(self, j: int):
        color = self._video.read(j)
        mask = None
        if self._masks is not None:
            mask = read_mask(self._masks[j])
            check_size(mask, self.width, self.height, self._masks[j], "mask")
        return color, None, mask, j / self.fps


class ArraySequence(Sequence):
    """An in-memory sequence (tests, the Python API).

    Parameters
    ----------
    colors : (T, H, W, 3) uint8 RGB
    depths : (T, H, W) float metres, optional (non-finite and negative values become 0)
    K : (3, 3) intrinsics, optional (anything :func:`parse_intrinsics` accepts)
    fps : frames per second
    masks : (T, H, W) integer instance ids, optional (0 = background)
    """

    kind = "arrays"

    def __init__(self, colors, depths=None, K=None, fps: float = DEFAULT_FPS, masks=None):
        colors = np.asarray(colors)
        if colors.ndim != 4 or colors.shape[3] != 3 or colors.dtype != np.uint8 or not len(colors):
            raise InputError(f"colors must be (T, H, W, 3) uint8 with T >= 1, got {colors.shape} {colors.dtype}")
        T, H, W = colors.shape[:3]
        self._colors = _frozen(colors)
        self._depths = self._masks = None
        if depths is not None:
            depths = np.array(depths, dtype=np.float32)
            if depths.shape != (T, H, W):
                raise InputError(f"depths must be (T, H, W) = {(T, H, W)} like colors, got {depths.shape}")
            depths[~np.isfinite(depths) | (depths < 0)] = 0.0
            self._depths = _frozen(depths)
        if masks is not None:
            masks = np.asarray(masks)
            if masks.shape != (T, H, W) or masks.dtype.kind not in "uib":
                raise InputError(f"masks must be (T, H, W) = {(T, H, W)} integer ids, got {masks.shape} {masks.dtype}")
            self._masks = _frozen(masks.astype(np.int32))
        if not np.isfinite(fps) or fps <= 0:
            raise InputError(f"fps must be > 0, got {fps}")
        super().__init__(n_frames=T, width=W, height=H, fps=fps, K=parse_intrinsics(K),
                         source=f"arrays ({T} frames)", has_depth=depths is not None, has_masks=masks is not None)

    def _read(self, j: int):
        depth = None if self._depths is None else self._depths[j]
        mask = None if self._masks is None else self._masks[j]
        return self._colors[j], depth, mask, j / self.fps


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, copy=True)
    arr.setflags(write=False)
    return arr


def open_sequence(path, *, intrinsics=None, depth_scale: float | None = None, masks=None,
                  frames: slice | str | None = None) -> Sequence:
    """Open an input sequence lazily; the kind is found from what ``path`` holds.

    Parameters
    ----------
    path : RGB-D folder (``rgb/ depth/ [masks/] cam_K.txt [meta.json]``), TUM folder
        (``rgb.txt depth.txt``), video file, folder of images, a single image, or a
        :class:`Sequence` (returned as is, after ``frames``)
    intrinsics : ``"fx,fy,cx,cy"``, a path to a cam_K.txt, or a (3, 3) array; overrides cam_K.txt
    depth_scale : metres per depth unit; overrides meta.json and the defaults (RGB-D folder
        :data:`RGBD_DEPTH_SCALE`, TUM :data:`TUM_DEPTH_SCALE`)
    masks : folder of instance-id mask images to use instead of ``seq/masks``; False ignores
        the input's masks (ovow then segments the objects itself)
    frames : slice or ``"a:b:step"`` string selecting frames

    Raises
    ------
    InputError : when the input cannot be read as given; the message says what to fix
    """
    sl = parse_frames(frames)
    if isinstance(path, Sequence):
        return path if frames is None else path.subset(sl)
    root = Path(path)
    K = parse_intrinsics(intrinsics)
    scale = _check_scale(depth_scale)
    if not root.exists():
        raise InputError(f"input {root} does not exist; give an RGB-D folder, a TUM folder, a video or image file(s)")
    if root.is_file():
        ext = root.suffix.lower()
        if ext in VIDEO_EXTS:
            seq = _VideoSequence(root, K, masks)
        elif ext in IMAGE_EXTS:
            colors = [root]
            seq = _FileSequence("image", root, colors, None, _mask_files(masks, None, colors), np.zeros(1),
                                DEFAULT_FPS, K, depth_scale=None, default_scale=1.0)
        else:
            raise InputError(
                f"input {root} is a {ext or 'suffix-less'} file; expected a video ({', '.join(VIDEO_EXTS)}) "
                f"or an image ({', '.join(IMAGE_EXTS)})"
            )
    elif (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        seq = _open_tum(root, K, scale, masks)
    elif (root / "rgb").is_dir():
        seq = _open_rgbd_dir(root, K, scale, masks)
    elif (root / "scene.json").is_file():
        raise InputError(f"{root} is a scene bundle, not an input sequence; read it with ovow.load({str(root)!r})")
    else:
        colors = list_images(root, IMAGE_EXTS)
        if not colors:
            raise InputError(
                f"{root} holds no frames: expected an RGB-D folder (rgb/ depth/ cam_K.txt), a TUM folder "
                f"(rgb.txt depth.txt), or image files ({', '.join(IMAGE_EXTS)})"
            )
        fps = float(_read_meta(root).get("fps", DEFAULT_FPS))
        if K is None and (root / "cam_K.txt").is_file():
            K = _read_K_file(root / "cam_K.txt")
        seq = _FileSequence("images", root, colors, None, _mask_files(masks, None, colors),
                            np.arange(len(colors)) / fps, fps, K, depth_scale=None, default_scale=1.0)
    return seq if frames is None else seq.subset(sl)
