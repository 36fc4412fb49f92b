"""JSON files checked against the versioned schemas in ``schemas/``."""

from __future__ import annotations

import json
import math
import os
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
from referencing import Registry, Resource

from rigdata.errors import InputError
from rigdata.io.atomic import tmp_path
from rigdata.io.files import JSON_LIMIT, read_limited

__all__ = [
    "schema_dir",
    "load_schema",
    "schema_errors",
    "read_json",
    "write_json",
    "validate_or_raise",
]


def schema_dir() -> Path:
    """The ``schemas/`` folder: ``$RIGDATA_SCHEMAS`` or the one next to the package."""
    env = os.environ.get("RIGDATA_SCHEMAS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "schemas"


@cache
def _registry() -> Registry:
    resources = []
    for p in sorted(schema_dir().glob("*.schema.json")):
        contents = json.loads(p.read_text())
        res = Resource.from_contents(contents)
        resources.append((p.name, res))
        resources.append((contents["$id"], res))
    return Registry().with_resources(resources)


@cache
def load_schema(name: str) -> dict:
    """Schema by short name, e.g. ``"capture"`` -> ``schemas/capture.schema.json``."""
    path = schema_dir() / f"{name}.schema.json"
    return json.loads(path.read_text())


def schema_errors(doc: Any, name: str, skip: tuple[str, ...] = ()) -> list[str]:
    """Every schema violation of ``doc`` as ``"<json path>: <message>"``, sorted by path;
    violations of the keywords in ``skip`` (e.g. ``"minimum"``, checked elsewhere with a
    better message) are left out."""
    validator = jsonschema.Draft202012Validator(load_schema(name), registry=_registry())
    errors = []
    for err in validator.iter_errors(doc):
        if err.validator in skip:
            continue
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        errors.append(f"{where}: {err.message}")
    errors += [f"{where}: non-finite number ({v})" for where, v in _non_finite(doc, "")]
    return sorted(errors)


def _non_finite(doc: Any, where: str):
    if isinstance(doc, float) and not math.isfinite(doc):
        yield where or "(top level)", doc
    elif isinstance(doc, dict):
        for k, v in doc.items():
            yield from _non_finite(v, f"{where}/{k}" if where else str(k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _non_finite(v, f"{where}/{i}" if where else str(i))


#: the deepest nesting of objects and arrays a JSON document rigdata reads may have
MAX_DEPTH = 32


def _depth_ok(text: str, limit: int) -> bool:
    """True when no point of ``text`` nests more than ``limit`` brackets deep (strings skipped):
    checked before parsing, so a deeply nested document never reaches the parser's recursion."""
    if text.count("[") + text.count("{") <= limit:
        return True
    depth, in_str, esc = 0, False, False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def read_json(path: str | Path, limit: int = JSON_LIMIT) -> Any:
    """Parse a JSON file; a missing, malformed, oversized (``limit`` bytes), too deeply nested
    (:data:`MAX_DEPTH`) or non-regular file (a device, a FIFO) raises :class:`InputError`
    naming it."""
    path = Path(path)
    data = read_limited(path, limit, "the JSON file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(
            f"cannot read: not UTF-8 text ({e.reason} at byte {e.start})", path
        ) from None
    if not _depth_ok(text, MAX_DEPTH):
        raise InputError(f"JSON nested deeper than {MAX_DEPTH} levels: refused", path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(
            f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}", path
        ) from None
    except RecursionError:  # pragma: no cover - _depth_ok refuses these first
        raise InputError(f"JSON nested deeper than {MAX_DEPTH} levels: refused", path) from None


def validate_or_raise(doc: Any, name: str, path: str | Path) -> None:
    """Raise :class:`InputError` listing every violation of schema ``name``."""
    errs = schema_errors(doc, name)
    if errs:
        raise InputError(f"does not match {name}.schema.json:\n  " + "\n  ".join(errs), path)


def write_json(path: str | Path, doc: Any) -> None:
    """Deterministic JSON (sorted keys, 2-space indent, trailing newline), written atomically."""
    path = Path(path)
    # before touching the disk
    text = json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n"
    tmp = tmp_path(path)
    try:
        tmp.write_text(text)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
