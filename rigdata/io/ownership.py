"""The one rule for every file rigdata writes or deletes (issue "nothing written outside
rigdata's outputs").

1. **Names come from rigdata, checked.** A name that comes from data (a shard key, a bench
   label, a view id, a capture id) becomes a path only through :func:`child`: one plain
   component (:data:`NAME`: letters, digits, ``_``, ``-`` and inner dots; no ``/``, no
   ``..``, no leading dot, at most 128 characters), resolved and checked to stay inside the
   folder it was joined to, and never through a link.
2. **Only inside folders rigdata claimed.** Output folders carry the marker
   (:func:`rigdata.io.atomic.claim_output_dir`); stage folders carry their ``stage.json``.
3. **A user's file inside a claimed folder is never deleted.** Before rigdata removes or
   replaces one of its folders, :func:`foreign_files` lists what in it rigdata did not write
   (by the folder's kind: a shard folder's index, a stage folder's record, a run folder's
   fixed names, a simulated capture's manifest); if anything is listed the operation is
   refused with :class:`~rigdata.errors.InputError` naming those files
   (:func:`check_removable`, :func:`replace_owned_dir`, :func:`remove_owned_dir`).
4. **A single file is replaced only when rigdata wrote it** (:func:`check_replaceable_json`:
   a JSON document whose ``created_by`` says rigdata, or a stage record).

Layer: ``io``; imports :mod:`rigdata.errors`, :mod:`rigdata.io.atomic`, :mod:`rigdata.io.layout`.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

from rigdata.errors import InputError
from rigdata.io.atomic import MARKER, OLD_PREFIX, TMP_PREFIX, replace_dir, write_marker
from rigdata.io.layout import RECORD, STAGES, ShardsLayout, TruthLayout, WorkLayout

__all__ = [
    "NAME",
    "check_name",
    "child",
    "marker_kind",
    "claim_work_dir",
    "foreign_files",
    "check_removable",
    "remove_owned_dir",
    "replace_owned_dir",
    "check_replaceable_json",
]

#: a name that data may give a file or folder: one plain path component
NAME = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9_-]|\.(?!\.)){0,127}$")
_SHARD = re.compile(r"^(?:train|test)-\d{6}\.tar$")
_MAX_LISTED = 5
_JSON_LIMIT = 64 << 20


def check_name(name: object, what: str, path: str | Path | None = None) -> str:
    """``name`` if it is one plain path component (:data:`NAME`), else :class:`InputError`
    naming ``what`` (e.g. "the bench label") and the rule."""
    if not isinstance(name, str) or not NAME.match(name) or name.endswith("."):
        raise InputError(
            f"{what} {name!r} is not a plain name (letters, digits, '_', '-' and inner dots, at "
            "most 128 characters; no '/', '..', leading dot or absolute path): rigdata writes only "
            "names it can keep inside its own folders",
            path,
        )
    return name


def child(root: str | Path, name: str, what: str, suffix: str = "") -> Path:
    """``root/<name><suffix>`` after :func:`check_name`, resolved and checked to stay inside
    ``root`` (no link out). Raises :class:`InputError` otherwise."""
    root = Path(root)
    check_name(name, what, root)
    p = root / f"{name}{suffix}"
    if p.is_symlink():
        raise InputError(
            f"{what} {name!r}: {p.name} is a link; rigdata never writes through one", p
        )
    base = root.resolve()
    if p.resolve().parent != base:
        raise InputError(f"{what} {name!r} leads outside {root}", p)
    return p


def _is_ours_tmp(name: str) -> bool:
    return name.startswith((TMP_PREFIX, OLD_PREFIX))


def marker_kind(path: str | Path) -> str | None:
    """The kind written in ``path``'s output marker, or None (no marker, or unreadable)."""
    m = Path(path) / MARKER
    try:
        if not m.is_file() or m.is_symlink() or m.stat().st_size > 4096:
            return None
        kind = json.loads(m.read_text()).get("kind")
        return kind if isinstance(kind, str) else None
    except (OSError, ValueError, AttributeError):
        return None


def _files(root: Path) -> Iterator[str]:
    """Every file, link or other non-folder under ``root`` (links are not followed), as
    POSIX paths relative to ``root``; rigdata's own temporaries are left out."""
    for p in sorted(root.iterdir()):
        if _is_ours_tmp(p.name):
            continue
        if p.is_dir() and not p.is_symlink():
            for q in _files(p):
                yield f"{p.name}/{q}"
        else:
            yield p.name


def _read_small_json(p: Path) -> object:
    try:
        if p.is_symlink() or not p.is_file() or p.stat().st_size > _JSON_LIMIT:
            return None
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _foreign_stage(folder: Path, stage: str) -> list[str]:
    rec = _read_small_json(folder / RECORD)
    if not isinstance(rec, dict) or rec.get("stage") != stage:
        return list(_files(folder))
    outputs = rec.get("outputs") if isinstance(rec.get("outputs"), dict) else {}
    own = {RECORD} | {k.split("/", 1)[1] for k in outputs if k.startswith(f"{stage}/")}
    return [f for f in _files(folder) if f not in own]


_LOGS = {"sfm-colmap.log", "sfm-attempts.json", MARKER}


def _foreign_work(root: Path) -> list[str]:
    lay = WorkLayout(root)
    out = []
    for p in sorted(root.iterdir()):
        if _is_ours_tmp(p.name):
            continue
        if p.name in STAGES and p.is_dir() and not p.is_symlink():
            out += [f"{p.name}/{f}" for f in _foreign_stage(p, p.name)]
        elif p == lay.logs and p.is_dir() and not p.is_symlink():
            out += [f"logs/{f}" for f in _files(p) if f not in _LOGS]
        elif p == lay.audit and _is_rigdata_json(p):
            continue
        elif p.name == MARKER and marker_kind(root) == "work":
            continue
        elif p.is_dir() and not p.is_symlink():
            out += [f"{p.name}/{f}" for f in _files(p)]
        else:
            out.append(p.name)
    return out


def _foreign_shards(root: Path) -> list[str]:
    idx = _read_small_json(ShardsLayout(root).index)
    listed = set()
    if isinstance(idx, dict) and isinstance(idx.get("shards"), list):
        listed = {s.get("name") for s in idx["shards"] if isinstance(s, dict)}
    own = {MARKER, ShardsLayout(root).index.name, ShardsLayout(root).pipeline.name}
    return [f for f in _files(root) if f not in own and not (f in listed and _SHARD.match(f))]


_RUN_FILES = {MARKER, ".lock", "run.json", "report.json", "report.html"}


def _foreign_run(root: Path) -> list[str]:
    out = []
    for p in sorted(root.iterdir()):
        if _is_ours_tmp(p.name) or (p.name in _RUN_FILES and p.is_file() and not p.is_symlink()):
            continue
        if p.name == "shards" and p.is_dir() and not p.is_symlink():
            out += [f"shards/{f}" for f in foreign_files(p)]
        elif p.name == "work" and p.is_dir() and not p.is_symlink():
            for w in sorted(p.iterdir()):
                if _is_ours_tmp(w.name):
                    continue
                if w.is_dir() and not w.is_symlink():
                    out += [f"work/{w.name}/{f}" for f in _foreign_work(w)]
                else:
                    out.append(f"work/{w.name}")
        elif p.name == "errors" and p.is_dir() and not p.is_symlink():  # bench gt's error maps
            out += [f"errors/{f}" for f in _files(p) if not f.endswith(".png") or "/" in f]
        elif p.is_dir() and not p.is_symlink():
            out += [f"{p.name}/{f}" for f in _files(p)]
        else:
            out.append(p.name)
    return out


def _foreign_capture(root: Path) -> list[str]:
    """A simulated capture: its manifest's images and DP halves, and its truth folder."""
    doc = _read_small_json(root / "capture.json")
    if not isinstance(doc, dict) or not isinstance(doc.get("views"), list):
        return list(_files(root))
    own = {"capture.json"}
    for v in doc["views"]:
        if not isinstance(v, dict):
            continue
        own.add(str(v.get("image")))
        dp = v.get("dual_pixel")
        if isinstance(dp, dict):
            own |= {str(dp.get("a")), str(dp.get("b"))}
    truth = TruthLayout(Path("truth"))
    own |= {
        truth.calibration.as_posix(),
        truth.optics.as_posix(),
        truth.scene.as_posix(),
        truth.preview.as_posix(),
    }
    depth_dir = truth.depth("x").parent.as_posix()
    return [
        f
        for f in _files(root)
        if f not in own
        and not (f.startswith(f"{depth_dir}/") and f.endswith(".exr") and f.count("/") == 2)
    ]


def foreign_files(root: str | Path) -> list[str]:
    """What under ``root`` rigdata did not write, as POSIX paths relative to it (empty: rigdata
    may remove or replace the folder). The folder's kind decides: a marked shard or run folder,
    a work folder, a stage folder (its ``stage.json``), a simulated capture; any other folder's
    files all count as foreign."""
    root = Path(root)
    if not root.exists() and not root.is_symlink():
        return []
    if root.is_symlink() or not root.is_dir():
        return [root.name]
    kind = marker_kind(root)
    if kind == "shards":
        return _foreign_shards(root)
    if kind == "run":
        return _foreign_run(root)
    if root.name in STAGES and (root / RECORD).is_file():
        return _foreign_stage(root, root.name)
    if kind == "work" or any((root / st / RECORD).is_file() for st in STAGES):
        return _foreign_work(root)
    if (root / "capture.json").is_file() and TruthLayout.of_capture(root).calibration.is_file():
        return _foreign_capture(root)
    return [f for f in _files(root) if f != MARKER]


def claim_work_dir(work: str | Path) -> Path:
    """Make sure the work folder ``work`` is rigdata's before a stage writes into it: missing or
    empty (created, and marked as a ``work`` folder), marked so already, or a work folder of an
    earlier rigdata (stage folders with their records and nothing foreign: marked now). Any other
    folder (a capture, a home folder, a user's project) is refused with :class:`InputError`:
    rigdata writes only inside folders it claimed."""
    work = Path(work)
    if work.is_symlink():
        raise InputError("the work folder is a link: give the folder itself", work)
    if work.exists() and not work.is_dir():
        raise InputError("the work folder is a file", work)
    if marker_kind(work) == "work":
        return work
    if work.is_dir() and any(not _is_ours_tmp(p.name) for p in work.iterdir()):
        legacy = any((work / st / RECORD).is_file() for st in STAGES) or (work / "logs").is_dir()
        foreign = _foreign_work(work) if legacy else [p.name for p in sorted(work.iterdir())]
        if foreign:
            shown = ", ".join(foreign[:_MAX_LISTED]) + (
                " ..." if len(foreign) > _MAX_LISTED else ""
            )
            raise InputError(
                f"is not empty and is not a rigdata work folder (it holds {shown}): rigdata writes "
                "only into folders it made; give a new or empty folder (-o)",
                work,
            )
    work.mkdir(parents=True, exist_ok=True)
    write_marker(work, "work")
    return work


def check_removable(root: str | Path, what: str) -> None:
    """Raise :class:`InputError` naming the files under ``root`` that rigdata did not write
    (:func:`foreign_files`), before rigdata removes or replaces ``root``."""
    foreign = foreign_files(root)
    if foreign:
        shown = ", ".join(foreign[:_MAX_LISTED]) + (
            f" and {len(foreign) - _MAX_LISTED} more" if len(foreign) > _MAX_LISTED else ""
        )
        raise InputError(
            f"{what} holds files rigdata did not write ({shown}): rigdata never deletes them; move "
            "them out of the folder, or choose another one",
            root,
        )


def remove_owned_dir(root: str | Path, what: str) -> None:
    """Remove rigdata's folder ``root`` after :func:`check_removable`."""
    root = Path(root)
    if not root.exists():
        return
    check_removable(root, what)
    shutil.rmtree(root)


def replace_owned_dir(tmp: Path, final: Path, what: str) -> None:
    """:func:`rigdata.io.atomic.replace_dir` after :func:`check_removable` of ``final``."""
    if final.exists() or final.is_symlink():
        check_removable(final, what)
    replace_dir(tmp, final)


def _is_rigdata_json(p: Path) -> bool:
    doc = _read_small_json(p)
    return isinstance(doc, dict) and (
        str(doc.get("created_by", "")).startswith("rigdata")
        or ("stage" in doc and "outputs" in doc)  # a stage record
        or set(doc) == {"work", "sections"}  # an audit.json of rigdata before created_by
    )


def check_replaceable_json(path: str | Path, what: str) -> Path:
    """``path`` may be (re)written by rigdata as a JSON report: missing, or a regular file holding
    a JSON document rigdata wrote (``created_by`` "rigdata ..."). Anything else (a user's file, a
    checkpoint, a folder, a link) is refused with :class:`InputError`."""
    path = Path(path)
    if path.is_symlink():
        raise InputError(f"{what} is a link: rigdata never writes through one", path)
    if path.exists() and (not path.is_file() or not _is_rigdata_json(path)):
        raise InputError(
            f"{what} exists and is not a report rigdata wrote: rigdata never overwrites what it did "
            "not write; give a new file name",
            path,
        )
    return path
