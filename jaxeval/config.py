"""Typed configuration: one frozen dataclass per config group, one generic loader from the Hydra tree.

Every group (``conf/<group>/default.yaml``) has a frozen dataclass whose fields are the group's keys,
declared with :func:`field` so each carries its documentation, bounds, choices and whether it changes
results (``semantic``). :func:`load` turns the plain (OmegaConf-resolved) dict into the dataclass:

- an unknown key fails fast, naming the key and the allowed ones (``collision.threadz``);
- values are checked against the annotation (bool, int, float, str, tuples, Optional, nested
  dataclasses, tuples of dataclasses, free-form dicts), bounds (``ge``/``gt``/``le``/``lt``) and
  ``choices``; a ``__post_init__`` that raises ``ValueError`` becomes a ``ConfigError`` with the path;
- a single number where a tuple is expected becomes a 1-tuple (so ``-m stability.thresholds_deg=5,20``
  sweeps one threshold per run);
- a nested dataclass field with ``flatten=True`` reads its keys from the parent level (the yaml stays
  flat while the code groups them).

:func:`semantic_dict` keeps exactly the semantic fields at any depth: the resume key hashes it, so
``collision.threads`` or ``stability.chunk`` (speed only) never block a resume.

Host side, standard library only (the bottom of the import graph).
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Literal, Mapping, Union

from .errors import ConfigError

# keys Hydra and the group files may carry beside the fields (never semantic)
IGNORED_KEYS = frozenset({"defaults", "name", "_target_"})


def field(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING, doc: str = "",
          semantic: bool = True, choices: tuple | None = None, ge: float | None = None, gt: float | None = None,
          le: float | None = None, lt: float | None = None, unit: str = "", flatten: bool = False,
          internal: bool = False) -> Any:
    """A config field: ``doc`` (one line, with the unit), ``semantic=False`` for keys that do not change
    results (threads, chunk sizes, progress), bounds and choices checked by :func:`load`; ``internal``
    fields are set by the code (e.g. from the run's seed), never from a config file."""
    md = dict(doc=doc, semantic=semantic, choices=None if choices is None else tuple(choices), ge=ge, gt=gt,
              le=le, lt=lt, unit=unit, flatten=flatten, internal=internal)
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=md)
    return dataclasses.field(default=default, metadata=md)


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_optional(tp) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) < len(typing.get_args(tp)):
            return True, args[0] if len(args) == 1 else Union[tuple(args)]
    return False, tp


def _convert(value: Any, tp: Any, path: str) -> Any:
    """``value`` checked and converted to annotation ``tp``; ConfigError naming ``path`` otherwise."""
    optional, inner = _is_optional(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{path} must be set (got null)")
    tp = inner
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path} must be a mapping of {sorted(f.name for f in dataclasses.fields(tp))}")
        return load(tp, value, path)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{path}={value!r} must be one of {list(allowed)}")
        return value
    if origin in (Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            try:
                return _convert(value, arg, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(" or ".join(errors))
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            value = [value]  # one number where a list is expected (sweeps)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{path}={list(value)!r} must have {len(args)} entries")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args))) if args \
            else tuple(value)
    if origin in (dict, Mapping) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path} must be a mapping")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}={value!r} must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"{path}={value!r} is not an integer")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}={value!r} is not a number")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{path}={value!r} is not finite")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}={value!r} must be a string")
        return value
    return value


def _check(value: Any, f: dataclasses.Field, path: str) -> None:
    md = f.metadata
    choices = md.get("choices")
    if choices is not None and value is not None:
        vals = value if isinstance(value, tuple) else (value,)
        bad = [v for v in vals if v not in choices]
        if bad:
            raise ConfigError(f"{path}={value!r} must be one of {list(choices)}")
    vals = value if isinstance(value, tuple) else (value,)
    for v in vals:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        for key, ok, word in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                              ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
            bound = md.get(key)
            if bound is not None and not ok(v, bound):
                raise ConfigError(f"{path}={value!r} must be {word} {bound}")


def allowed_keys(cls) -> list[str]:
    """The keys a group accepts (flattened sub-dataclasses contribute their own)."""
    out = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        if f.metadata.get("flatten"):
            out += allowed_keys(_is_optional(hints[f.name])[1])
        else:
            out.append(f.name)
    return out


def load(cls, data: Mapping | None, path: str = ""):
    """The frozen dataclass ``cls`` from a plain mapping (a Hydra group), every key validated."""
    data = dict(data or {})
    prefix = f"{path}." if path else ""
    allowed = set(allowed_keys(cls))
    unknown = sorted(k for k in data if k not in allowed and k not in IGNORED_KEYS)
    if unknown:
        raise ConfigError(f"unknown config key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(prefix + k for k in unknown)}; allowed in {path or 'the top level'}: "
                          f"{', '.join(sorted(allowed))}")
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if f.metadata.get("flatten"):
            sub = _is_optional(tp)[1]
            kwargs[f.name] = load(sub, {k: data[k] for k in allowed_keys(sub) if k in data}, path)
            continue
        if f.name not in data or f.metadata.get("internal"):
            continue
        value = _convert(data[f.name], tp, prefix + f.name)
        _check(value, f, prefix + f.name)
        kwargs[f.name] = value
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"invalid {path or 'config'}: {exc}") from exc


def semantic_dict(obj: Any) -> Any:
    """The fields of a config dataclass that change results, at any depth (the resume key's input)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: semantic_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.metadata.get("semantic", True)}
    if isinstance(obj, (list, tuple)):
        return [semantic_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): semantic_dict(v) for k, v in obj.items()}
    return obj


def to_dict(obj: Any, flat: bool = True) -> Any:
    """Every field (flattened sub-dataclasses back at the parent level when ``flat``): the yaml shape."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict = {}
        for f in dataclasses.fields(obj):
            v = to_dict(getattr(obj, f.name), flat)
            if flat and f.metadata.get("flatten") and isinstance(v, dict):
                out.update(v)
            else:
                out[f.name] = v
        return out
    if isinstance(obj, (list, tuple)):
        return [to_dict(v, flat) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v, flat) for k, v in obj.items()}
    return obj
