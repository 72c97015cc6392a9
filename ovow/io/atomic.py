"""Atomic output: build a folder (or file) beside its destination, then rename it into place.

Every writer in ovow (bundles, exports, synthetic sequences) goes through here, so a
failure or an interrupt never leaves a half-written result at the output path.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from ovow.errors import OvowError


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, replace_if: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``path`` when the block succeeds.

    ``path`` must not exist, be an empty folder, or satisfy ``replace_if`` (for example
    "is an ovow bundle"); anything else is refused so user files are never clobbered.
    On error the temporary folder is removed and ``path`` is untouched.
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise OvowError(f"output path {path} exists and is a file; give a folder path that does not exist")
        empty = not any(path.iterdir())
        if not empty and not (replace_if and replace_if(path)):
            raise OvowError(
                f"output folder {path} exists and is not empty; remove it or choose another output path"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o755)  # mkdtemp makes 0700 folders
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path that becomes ``path`` when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
