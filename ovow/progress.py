"""Progress for long-running work: a bar on a terminal, log lines otherwise.

Library code never prints; it wraps loops in :func:`progress`, which writes to stderr
only when stderr is a terminal (and ``OVOW_PROGRESS`` is not ``0``), and otherwise
logs at INFO every ~10 %. ``OVOW_PROGRESS=1`` forces the bar (e.g. under CI logs).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")
log = logging.getLogger("ovow")


def _bar_enabled() -> bool:
    flag = os.environ.get("OVOW_PROGRESS")
    if flag is not None:
        return flag not in ("0", "", "false", "no")
    return sys.stderr.isatty()


def progress(items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """Yield from ``items`` while reporting ``desc: k/total`` with elapsed time."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    bar = _bar_enabled()
    start = time.perf_counter()
    step = max(1, (total or 10) // 10)
    k = 0
    for k, item in enumerate(items, 1):
        yield item
        elapsed = time.perf_counter() - start
        if bar:
            of = f"/{total}" if total else ""
            sys.stderr.write(f"\r{desc}: {k}{of} [{elapsed:.1f} s]")
            sys.stderr.flush()
        elif k % step == 0 or k == total:
            log.info("%s: %d%s (%.1f s)", desc, k, f"/{total}" if total else "", elapsed)
    if bar and k:
        sys.stderr.write("\n")
        sys.stderr.flush()


def stage(desc: str):
    """Context manager logging the start and duration of a pipeline stage."""
    return _Stage(desc)


class _Stage:
    def __init__(self, desc: str):
        self.desc = desc
        self.seconds = 0.0

    def __enter__(self):
        self._t0 = time.perf_counter()
        if _bar_enabled():
            sys.stderr.write(f"{self.desc} ...\n")
        log.info("%s ...", self.desc)
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self._t0
        log.info("%s done in %.2f s", self.desc, self.seconds)
        return False
