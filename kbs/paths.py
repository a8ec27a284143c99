"""Names that become directories: a run, an experiment. One check, used everywhere a name meets a path.

A name is one path component under its parent directory (``runs/NAME``): never ``.`` or ``..``, no
slash or backslash, no leading or trailing white space, no control characters, not empty. And the
directory it names must resolve inside the parent, also when ``runs/NAME`` is a symbolic link.
"""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path

from .errors import RefusedError, UsageError


class BadNameError(UsageError, ValueError):
    """A name that cannot be a directory name (empty, white space at an end, control characters)."""


class PathEscapeError(RefusedError, ValueError):
    """A name or link that would put a directory outside its parent (``..``, ``a/b``, ``/abs``, a symlink out)."""


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def check_name(name, what: str = "run name") -> str:
    """`name` if it is a plain directory name; else BadNameError or PathEscapeError saying why and what to do."""
    if not isinstance(name, str):
        raise BadNameError(f"bad {what} {name!r}: {_article(what)} {what} is a string")
    hint = f"{_article(what)} {what} is one directory name, like exp1 or paper-R-s0"
    if name in (".", "..") or "/" in name or "\\" in name or os.sep in name or (os.altsep and os.altsep in name):
        raise PathEscapeError(
            f"refused {what} {name!r}: it would name a directory outside its parent (no '.', '..', '/' or '\\'); {hint}"
        )
    if not name:
        raise BadNameError(f"empty {what}: {hint}")
    if name.strip() != name:
        raise BadNameError(f"bad {what} {name!r}: leading or trailing white space; {hint}")
    bad = [c for c in name if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")]
    if bad:
        raise BadNameError(f"bad {what} {name!r}: it holds control characters ({', '.join(map(repr, bad))}); {hint}")
    return name


def child_dir(parent: str | os.PathLike, name, what: str = "run name") -> Path:
    """``parent/name`` after checking `name` (see `check_name`) and that the directory resolves inside
    `parent` (a symbolic link ``parent/name`` pointing elsewhere is refused). Returns the unresolved
    ``Path(parent) / name``, so messages and records keep the path the user gave."""
    check_name(name, what)
    parent = Path(parent)
    d = parent / name
    base = parent.resolve()
    real = d.resolve()
    if real.parent != base:
        raise PathEscapeError(
            f"refused {what} {name!r}: {d} resolves to {real}, outside {parent} (a symbolic link?); "
            "remove the link or choose another name"
        )
    return d
