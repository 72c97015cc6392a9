"""Label sanitising shared by every exporter: identifiers for MJCF / USD names, ASCII file names.

Scene labels are already free of path separators and control characters (see
:func:`ovow.scene.label_problems`), but they may hold spaces, quotes, markup characters
or any unicode, and USD prim names must match ``[A-Za-z_][A-Za-z0-9_]*``. The mapping
is a pure function of the label, so the same scene always gives the same names; when
two labels sanitise to the same name, :func:`unique_safe_names` tells them apart with a
short hash of the original label (not a counter, so the result does not depend on the
order the labels come in).
"""

from __future__ import annotations

import hashlib
import re
import unicodedata
from collections.abc import Iterable

#: longest identifier produced (MuJoCo and USD accept more; file systems allow 255 bytes)
MAX_NAME_LENGTH = 64
_NON_IDENT = re.compile(r"[^A-Za-z0-9_]+")
_NON_FILE = re.compile(r"[^A-Za-z0-9_.-]+")


def _digest(label: str, n: int = 8) -> str:
    return hashlib.sha256(label.encode("utf-8")).hexdigest()[:n]


def _ascii(label: str) -> str:
    """Unicode to its closest ASCII spelling (accents dropped); other characters vanish."""
    return unicodedata.normalize("NFKD", label).encode("ascii", "ignore").decode("ascii")


def _bounded(name: str, label: str, limit: int) -> str:
    """Cut ``name`` to ``limit`` characters, keeping it unique with a hash of the full label."""
    if len(name) <= limit:
        return name
    return f"{name[: limit - 9]}_{_digest(label)}"


def safe_name(label: str) -> str:
    """An identifier ``[A-Za-z_][A-Za-z0-9_]*`` (at most :data:`MAX_NAME_LENGTH` characters) for ``label``.

    Labels that are already identifiers are returned unchanged. Characters outside the
    set become ``_``; a label with nothing ASCII left (e.g. all CJK) becomes
    ``obj_<hash>``, and whenever characters were lost the hash of the original label is
    appended, so different labels rarely meet (see :func:`unique_safe_names` for when they do).
    """
    if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", label) and len(label) <= MAX_NAME_LENGTH:
        return label
    name = _NON_IDENT.sub("_", _ascii(label)).strip("_")
    if not name:
        return f"obj_{_digest(label)}"
    if name[0].isdigit():
        name = "_" + name
    return _bounded(f"{name}_{_digest(label)}", label, MAX_NAME_LENGTH)


def unique_safe_names(labels: Iterable[str]) -> dict[str, str]:
    """``{label: name}`` with distinct :func:`safe_name` results for distinct labels.

    Names that two labels share get a longer hash of each label (deterministic, order
    independent); the loop only runs again in the astronomically unlikely case that
    the longer hashes meet too.
    """
    labels = sorted(set(labels))
    names = {label: safe_name(label) for label in labels}
    width = 8
    while True:
        seen: dict[str, list[str]] = {}
        for label, name in names.items():
            seen.setdefault(name, []).append(label)
        clashes = [group for group in seen.values() if len(group) > 1]
        if not clashes:
            return names
        width += 8
        for group in clashes:
            for label in group:
                base = safe_name(label)[: MAX_NAME_LENGTH - width - 1]
                names[label] = f"{base}_{_digest(label, width)}"


def unique_names_avoiding(labels: Iterable[str], reserved: Iterable[str]) -> dict[str, str]:
    """:func:`unique_safe_names`, with a name in ``reserved`` renamed ``<name>_obj`` (``_`` appended until free).

    Clashes are resolved in label order, so the result is still a pure function of the labels.
    """
    reserved = set(reserved)
    names = unique_safe_names(labels)
    taken = set(names.values())
    for label, name in sorted(names.items()):
        if name in reserved:
            new = f"{name}_obj"
            while new in taken:
                new += "_"
            names[label] = new
            taken.add(new)
    return names


def safe_filename(label: str) -> str:
    """A file-name stem of ASCII ``[A-Za-z0-9_.-]`` (at most :data:`MAX_NAME_LENGTH` characters), never hidden.

    Like :func:`safe_name` but keeps ``.`` and ``-``; never starts with ``.`` or ``-``
    so it cannot be a hidden file, a relative path component or a command-line option.
    """
    name = _NON_FILE.sub("_", _ascii(label)).lstrip(".-")
    if name == label and len(name) <= MAX_NAME_LENGTH:
        return name
    if not name.strip("_"):
        return f"obj_{_digest(label)}"
    return _bounded(f"{name}_{_digest(label)}", label, MAX_NAME_LENGTH)
