"""Stage-output cache: reconstructed scenes stored under a content hash of input + config.

``ovow export INPUT`` after ``ovow recon INPUT`` finds the scene here instead of
reconstructing again. Keys hash the decoded frames (colour, depth, masks), the
intrinsics and fps, the configuration of every stage, the backends chosen and the ovow
version, so any change to what would be computed gives a new key. Entries are scene
bundles written atomically (a crash never leaves a half entry that later reads as a hit).

Location: ``$OVOW_CACHE/recon`` if ``OVOW_CACHE`` is set (``0``/``off`` disables this
cache), else ``~/.cache/ovow/recon`` (the hull cache of the exporters sits beside it). Entries are never evicted automatically; delete the folder to
reclaim the space.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from ovow import __version__
from ovow.errors import OvowError

log = logging.getLogger("ovow.recon")

_OFF = ("0", "off", "no", "false", "")


def cache_root(override: str | os.PathLike | None = None) -> Path | None:
    """The cache folder, or None when caching is switched off by ``OVOW_CACHE=0``."""
    if override is not None:
        return Path(override)
    env = os.environ.get("OVOW_CACHE")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env) / "recon"
    return Path.home() / ".cache" / "ovow" / "recon"


class InputHasher:
    """Incremental blake2b over a sequence's frames, fed while they are loaded."""

    def __init__(self, K: np.ndarray, fps: float, width: int, height: int):
        self._h = hashlib.blake2b(digest_size=16)
        self._h.update(np.ascontiguousarray(K, np.float64).tobytes())
        self._h.update(json.dumps([float(fps), int(width), int(height)]).encode())

    def frame(self, color: np.ndarray, depth: np.ndarray | None, mask: np.ndarray | None) -> None:
        for arr in (color, depth, mask):
            self._h.update(b"-" if arr is None else np.ascontiguousarray(arr).tobytes())

    def hexdigest(self) -> str:
        return self._h.hexdigest()


def jsonable(value):
    """Plain JSON-like copy of configs (dataclasses -> dicts, tuples -> lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def stage_key(*parts) -> str:
    """Hash of ``parts`` (strings, dataclass configs, dicts), with the ovow version."""
    blob = json.dumps([__version__, *map(jsonable, parts)], sort_keys=True, default=repr)
    return hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


class SceneCache:
    """Scene bundles by key under ``root/<stage>/<key>``; a ``None`` root caches nothing."""

    def __init__(self, root: Path | None):
        self.root = root

    def _path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def get(self, stage: str, key: str):
        """The cached :class:`~ovow.Scene`, or None (also when the entry cannot be read)."""
        if self.root is None:
            return None
        path = self._path(stage, key)
        if not path.is_dir():
            return None
        from ovow.io.bundle import load_bundle

        try:
            return load_bundle(path)
        except OvowError as exc:  # a corrupt or outdated entry is a miss, not a failure
            log.warning("ignoring unreadable cache entry %s: %s", path, exc)
            return None

    def put(self, stage: str, key: str, scene) -> None:
        """Store ``scene``; a cache that cannot be written is logged and skipped, never fatal."""
        if self.root is None:
            return
        path = self._path(stage, key)
        if path.exists():
            return
        try:
            scene.save(path)
        except (OSError, OvowError) as exc:
            log.warning("could not write the recon cache at %s (%s); continuing without it", path, exc)
