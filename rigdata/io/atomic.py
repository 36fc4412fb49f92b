"""Temporaries, atomic replacement and output-folder markers: how rigdata never deletes
or overwrites what it did not write.

- Every temporary file or folder is named ``.rigdata-tmp-<name>-<pid>`` beside its
  target, and a replaced one ``.rigdata-old-<name>-<pid>``. Only names of this form are
  ever cleaned, so a user's ``.thesis.tmp.tex`` is never touched.
- :func:`clean_leftovers` removes those of one target whose process is gone (what a
  killed command left); every command calls it for its own targets before it starts.
- An output folder that rigdata fills (``pack -o``, ``run -o``) carries a marker file
  (:data:`MARKER`). :func:`claim_output_dir` accepts a missing or empty folder or one with
  the marker, and refuses anything else.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
from pathlib import Path

from rigdata.errors import InputError

__all__ = [
    "TMP_PREFIX",
    "OLD_PREFIX",
    "MARKER",
    "tmp_path",
    "old_path",
    "clean_leftovers",
    "clean_tree",
    "claim_output_dir",
    "is_rigdata_output",
    "replace_dir",
]

TMP_PREFIX = ".rigdata-tmp-"
OLD_PREFIX = ".rigdata-old-"
MARKER = ".rigdata-output"
_LEFTOVER = re.compile(r"^\.rigdata-(?:tmp|old)-(?P<name>.+)-(?P<pid>\d+)$")


def tmp_path(target: str | Path) -> Path:
    """The temporary beside ``target`` that this process writes before renaming it into place."""
    target = Path(target)
    return target.with_name(f"{TMP_PREFIX}{target.name}-{os.getpid()}")


def old_path(target: str | Path) -> Path:
    """Where this process moves an existing ``target`` aside while replacing it."""
    target = Path(target)
    return target.with_name(f"{OLD_PREFIX}{target.name}-{os.getpid()}")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # our own leftover from an earlier call in this process: not in use
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def clean_leftovers(target: str | Path) -> int:
    """Remove the temporaries of ``target`` (``.rigdata-tmp-<name>-<pid>``, ``.rigdata-old-...``)
    whose process no longer runs. Returns how many were removed."""
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return 0
    n = 0
    for p in parent.iterdir():
        m = _LEFTOVER.match(p.name)
        if m and m["name"] == target.name and not _alive(int(m["pid"])):
            _remove(p)
            n += 1
    return n


def clean_tree(root: str | Path) -> int:
    """Remove every rigdata temporary under ``root`` whose process no longer runs (what killed
    runs left). Nothing else is touched."""
    n = 0
    root = Path(root)
    if not root.is_dir():
        return 0
    for p in sorted(root.rglob(".rigdata-*"), key=lambda q: len(q.parts), reverse=True):
        m = _LEFTOVER.match(p.name)
        if m and not _alive(int(m["pid"])) and (p.exists() or p.is_symlink()):
            _remove(p)
            n += 1
    return n


def is_rigdata_output(path: str | Path, kind: str | None = None) -> bool:
    """True when ``path`` is a folder rigdata made (it has the marker, of ``kind`` if given)."""
    m = Path(path) / MARKER
    if not m.is_file():
        return False
    if kind is None:
        return True
    try:
        return json.loads(m.read_text()).get("kind") == kind
    except (OSError, ValueError, AttributeError):
        return False


def write_marker(path: str | Path, kind: str) -> None:
    from rigdata import __version__

    # no timestamp: outputs stay byte-reproducible
    (Path(path) / MARKER).write_text(
        json.dumps({"kind": kind, "created_by": f"rigdata {__version__}"}) + "\n"
    )


def claim_output_dir(path: str | Path, kind: str, what: str, own: tuple[str, ...] = ()) -> Path:
    """Make sure ``path`` may be filled (and later replaced) by rigdata as a ``kind`` folder:
    missing or empty (the marker is written), or marked by rigdata as ``kind``. Anything else is
    refused with :class:`InputError`: rigdata never deletes what it did not write. Names in ``own``
    (e.g. a run's ``.lock``) do not make the folder non-empty."""
    path = Path(path)
    if path.is_symlink():  # a link could lead into any folder, rigdata's or not
        raise InputError(f"{what} is a link: give the folder itself", path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} must be a folder; this is a file", path)
    if path.is_dir():
        if is_rigdata_output(path, kind):
            return path
        if any(p.name not in own for p in path.iterdir()):
            other = is_rigdata_output(path)
            raise InputError(
                f"{what} is not empty and is not a rigdata {kind} folder"
                + (" (it is another kind of rigdata output)" if other else f" (no {MARKER} marker)")
                + ": rigdata never overwrites what it did not write; give a new or empty folder",
                path,
            )
    path.mkdir(parents=True, exist_ok=True)
    write_marker(path, kind)
    return path


def replace_dir(tmp: Path, final: Path) -> None:
    """Move the finished folder ``tmp`` to ``final``, replacing an earlier ``final`` (which the
    caller has checked is rigdata's). A crash in between leaves ``final`` or the old one
    beside it under a ``.rigdata-old-`` name, which the next call cleans."""
    old = old_path(final)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


def describe_os_error(e: OSError) -> str | None:
    """A user-facing sentence for environment failures (disk full, read-only, permissions), or None."""
    known = {
        errno.ENOSPC: "no space left on the device",
        errno.EROFS: "the file system is read-only",
        errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted",
        errno.EDQUOT: "disk quota exceeded",
    }
    if e.errno in known:
        where = e.filename or ""
        prefix = f"{where}: " if where else ""
        return f"{prefix}{known[e.errno]} (cannot write there; free space or choose another folder)"
    return None
