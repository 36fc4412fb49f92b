"""Pipeline configuration: defaults in code -> pipeline TOML -> ``--set`` overrides.

A pipeline file (``pipelines/*.toml``) has one table per stage (``[sfm]``,
``[mvs]``, ...) whose keys are the fields of that stage's frozen config
dataclass. Unknown stages or keys, and values of the wrong type, are errors
that name the file and key. The resolved configuration is stored in each
stage's ``stage.json`` and compared before a result is reused.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any

from rigdata.checks import BOUNDS, ConfigError
from rigdata.errors import InputError
from rigdata.stages import STAGES
from rigdata.stages.pack import PackConfig

__all__ = ["stage_configs", "load_pipeline", "parse_overrides", "build", "pipeline_schema"]


def stage_configs() -> dict[str, type]:
    """Stage name -> config dataclass, for every stage a pipeline can configure: the registered
    stages in pipeline order (:data:`rigdata.stages.STAGES`), then ``pack``."""
    return {s.name: s.config for s in STAGES} | {"pack": PackConfig}


def load_pipeline(path: str | Path | None) -> dict[str, dict]:
    if path is None:
        return {}
    from rigdata.io.files import TEXT_LIMIT, read_limited

    path = Path(path)
    if not path.exists():
        raise InputError("pipeline file not found", path)
    data = read_limited(path, TEXT_LIMIT, "the pipeline file")  # regular files only, bounded
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError("not a text file (a pipeline file is UTF-8 TOML)", path) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"invalid TOML: {e}", path) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path) from None
    from rigdata.io.jsonio import schema_errors

    # the bounds are checked by the configs themselves, with a message naming the key
    errs = schema_errors(doc, "pipeline", skip=("minimum", "maximum", "exclusiveMinimum"))
    if errs:
        raise InputError(
            "not a valid pipeline (schemas/pipeline.schema.json): " + "; ".join(errs[:5]), path
        )
    doc.pop("pipeline", None)  # [pipeline] holds name/description only
    doc.pop("schema_version", None)
    return doc


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
    elif typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
    elif typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
    elif typ is str or (isinstance(typ, type) and issubclass(typ, str)):
        if isinstance(value, str):
            try:
                return typ(value)
            except ValueError:
                choices = (
                    ", ".join(getattr(typ, "__members__", {}).values())
                    if hasattr(typ, "__members__")
                    else ""
                )
                raise InputError(f"{where}: {value!r} is not one of {choices}") from None
    elif origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.strip("()[]").split(",")]
        args = typing.get_args(typ)
        if isinstance(value, (list, tuple)) and len(value) == len(args):
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    raise InputError(f"{where}: {value!r} is not a valid {getattr(typ, '__name__', typ)}")


def parse_overrides(items: tuple[str, ...] | list[str]) -> dict[str, dict]:
    """``["mvs.num_planes=64", ...]`` -> ``{"mvs": {"num_planes": "64"}}`` (strings; typed later)."""
    out: dict[str, dict] = {}
    for it in items:
        if "=" not in it or "." not in it.split("=", 1)[0]:
            raise InputError(f"--set {it!r}: expected STAGE.KEY=VALUE, e.g. mvs.num_planes=64")
        key, value = it.split("=", 1)
        stage, field = key.split(".", 1)
        out.setdefault(stage.strip(), {})[field.strip()] = value.strip()
    return out


def build(
    pipeline: str | Path | None = None, overrides: tuple[str, ...] | list[str] = ()
) -> dict[str, Any]:
    """Resolved config objects ``{stage: Config}`` for every known stage."""
    classes = stage_configs()
    layers = [(str(pipeline), load_pipeline(pipeline)), ("--set", parse_overrides(overrides))]
    values: dict[str, dict] = {s: {} for s in classes}
    origin: dict[str, str] = {}
    for src, layer in layers:
        for stage, table in layer.items():
            if stage not in classes:
                raise InputError(f"{src}: unknown stage [{stage}] (known: {', '.join(classes)})")
            if not isinstance(table, dict):
                raise InputError(f"{src}: [{stage}] must be a table")
            fields = {f.name: f for f in dataclasses.fields(classes[stage])}
            hints = typing.get_type_hints(classes[stage])
            for k, v in table.items():
                if k not in fields:
                    raise InputError(f"{src}: unknown key {stage}.{k} (known: {', '.join(fields)})")
                values[stage][k] = _coerce(v, hints[k], f"{src}: {stage}.{k}")
                origin[f"{stage}.{k}"] = src
    out = {}
    for s in classes:
        try:
            out[s] = classes[s](**values[s])
        except ConfigError as e:  # a range check: say which layer set the key
            where = origin.get(f"{e.stage}.{e.key}")
            raise InputError(
                f"{where}: {e}" if where else f"{e} (a combination of settings)"
            ) from None
    return out


def _json_type(typ: Any) -> dict:
    origin = typing.get_origin(typ)
    if typ is bool:
        return {"type": "boolean"}
    if typ is int:
        return {"type": "integer"}
    if typ is float:
        return {"type": "number"}
    if isinstance(typ, type) and issubclass(typ, str) and hasattr(typ, "__members__"):
        return {"enum": [m.value for m in typ]}
    if typ is str:
        return {"type": "string"}
    if origin is tuple:
        return {
            "type": "array",
            "prefixItems": [_json_type(a) for a in typing.get_args(typ)],
            "minItems": len(typing.get_args(typ)),
            "maxItems": len(typing.get_args(typ)),
        }
    if typ is dict or origin is dict:
        return {"type": "object"}
    return {}


def pipeline_schema() -> dict:
    """``schemas/pipeline.schema.json``, generated from the stage config dataclasses
    (a test checks that the committed file equals this)."""
    stages = {}
    for name, cls in stage_configs().items():
        hints = typing.get_type_hints(cls)
        cls()  # its __post_init__ records the bounds check_range enforces
        bounds = BOUNDS.get(name, {})
        stages[name] = {
            "type": "object",
            "additionalProperties": False,
            "description": (cls.__doc__ or "").split("\n")[0],
            "properties": {
                f.name: _json_type(hints[f.name])
                | (bounds.get(f.name, {}) if hints[f.name] in (int, float) else {})
                for f in dataclasses.fields(cls)
            },
        }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://rigdata.dev/schemas/pipeline.schema.json",
        "title": "rigdata pipeline (pipelines/*.toml, read with tomllib)",
        "description": "One table per stage; its keys are the fields of the stage's config dataclass. "
        "Generated by rigdata.config.pipeline_schema().",
        "type": "object",
        "additionalProperties": False,
        "properties": {
            "schema_version": {"const": "1.0"},
            "pipeline": {
                "type": "object",
                "properties": {"name": {"type": "string"}, "description": {"type": "string"}},
                "additionalProperties": False,
            },
            **stages,
        },
    }
