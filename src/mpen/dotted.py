"""Settings as dotted keys: ``--set KEY=VALUE`` over a tree of settings dataclasses (``table.gamma``,
``training.max_epochs``), the same rule for every command that takes it. No JAX, nothing of mpen."""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any


def parse_value(value: str, like: Any) -> Any:
    """``value`` as the type of ``like`` (the setting's current value): true/false, int, float, a
    comma-separated list for a tuple, else the string."""
    if isinstance(like, bool):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {value!r}")
    if isinstance(like, int):
        return int(value)
    if isinstance(like, float):
        return float(value)
    if isinstance(like, tuple):
        return tuple(v for v in value.split(",") if v)
    return value


def show_value(value: Any) -> str:
    """A value as ``--set`` takes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def setting_keys(cfg: Any, prefix: str = "", skip: Iterable[str] = ()) -> list[tuple[str, str, str]]:
    """(dotted key, type, current value as --set takes it) for every leaf setting of a dataclass tree;
    ``skip``: full keys left out."""
    skip = set(skip)
    out = []
    for f in dataclasses.fields(cfg):
        if f"{prefix}{f.name}" in skip:
            continue
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += setting_keys(value, f"{prefix}{f.name}.", skip)
        else:
            kind = "list" if isinstance(value, tuple) else type(value).__name__
            out.append((f"{prefix}{f.name}", kind, show_value(value)))
    return out


def override(
    cfg: Any,
    key: str,
    value: str,
    prefix: str = "",
    reserved: Mapping[str, str] | None = None,
    hint: str = "",
) -> Any:
    """A copy of the dataclass ``cfg`` with the dotted field ``key`` set from the string (its
    ``__post_init__`` checks the value); an unknown key names the closest known one. ``reserved``: full keys
    refused with their message; ``hint``: where the keys are listed, added to an unknown key's message."""
    reserved = reserved or {}
    head, _, rest = key.partition(".")
    full = f"{prefix}{head}"
    if full in reserved:
        raise ValueError(reserved[full])
    fields = {f.name for f in dataclasses.fields(cfg)}
    if head not in fields:
        keys = [k for k, _, _ in setting_keys(cfg, prefix, reserved)]
        close = difflib.get_close_matches(f"{prefix}{key}", keys, n=1, cutoff=0.6)
        near = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"unknown setting {prefix + key!r}{near}; fields here: {', '.join(sorted(fields))}{hint}"
        )
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"setting {full!r} has no sub-fields")
        return dataclasses.replace(cfg, **{head: override(current, rest, value, f"{full}.", reserved, hint)})
    if dataclasses.is_dataclass(current):
        example = f"{full}.{dataclasses.fields(current)[0].name}"
        raise ValueError(f"setting {full!r} is a group; set one of its fields, e.g. {example}")
    like = current if current is not None else declared_like(type(cfg), head)
    return dataclasses.replace(cfg, **{head: parse_setting(full, value, like)})


def override_group(cfg: Any, pairs: Iterable[tuple[str, str]], group: str) -> Any:
    """``cfg`` with ``--set`` (key, value) ``pairs`` applied in order, each key a field of the settings
    group ``group`` named as ``KEY`` or ``GROUP.KEY`` (messages name it ``GROUP.KEY``)."""
    for key, value in pairs:
        cfg = override(cfg, key.removeprefix(f"{group}."), value, f"{group}.")
    return cfg


def at_least(name: str, value: Any, low: Any) -> None:
    """ValueError naming the setting ``name`` unless ``value`` (None: not given) is at least ``low``."""
    if value is not None and not value >= low:
        raise ValueError(f"{name} must be at least {low}, got {value}")


def parse_setting(key: str, value: str, like: Any) -> Any:
    """:func:`parse_value`, with a ValueError naming the setting ``key`` and the type it expects."""
    try:
        return parse_value(value, like)
    except ValueError as e:
        kind = "true or false" if isinstance(like, bool) else a_kind(type(like).__name__)
        raise ValueError(f"setting {key!r} expects {kind}, got {value!r}") from e


def declared_like(cls: Any, name: str) -> Any:
    """A value of the type a field declares, for parsing a setting whose current value is None (``float |
    None`` -> 0.0); a string where the declaration allows one or names no plain type."""
    try:
        hint = typing.get_type_hints(cls)[name]
    except Exception:  # an annotation that does not resolve: parse as text
        return ""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    options = [o for o in options if o is not type(None)]
    if str in options or not options:
        return ""
    first = typing.get_origin(options[0]) or options[0]
    for kind, sample in ((bool, False), (int, 0), (float, 0.0), (tuple, ())):
        if first is kind:
            return sample
    return ""


def key_values(items: Iterable[str], flag: str = "--set") -> list[tuple[str, str]]:
    """``KEY=VALUE`` strings as (key, value) pairs, stripped; ValueError for one without '='."""
    out = []
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"{flag} expects KEY=VALUE, got {item!r}")
        out.append((key.strip(), value.strip()))
    return out


def a_kind(name: str) -> str:
    """'an int', 'a float': a type's name with its article."""
    return f"{'an' if name[:1] in 'aeiou' else 'a'} {name}"


# --------------------------------------------------------------------------------------------------------
# field metadata: settings added after the first files, and a setting's command-line help

ADDED = "added"  # field metadata: (kind of file, format version that first has the field)
FILE_KINDS = ("model", "run")  # model directories and the network cache; run directories
HELP = "help"  # field metadata: the command-line help of a setting that a command offers as an option
CHOICES = "choices"  # field metadata: the values a text setting takes (an option's choices)


def added(
    kind: str, since: int = 2, help: str | None = None, choices: tuple[str, ...] = (), **field_args: Any
) -> Any:
    """A settings field that ``kind`` files (:data:`FILE_KINDS`) of format versions below ``since`` lack:
    recorded only away from its default, so that the older files still load, their cache keys stay and
    their runs resume. ``help``, ``choices``: as :func:`documented`. ``field_args``: those of
    :func:`dataclasses.field` (``default``, ``default_factory``)."""
    if kind not in FILE_KINDS:
        raise ValueError(f"kind must be one of {', '.join(FILE_KINDS)}, got {kind!r}")
    return dataclasses.field(metadata=_meta(help, choices) | {ADDED: (kind, since)}, **field_args)


def documented(help: str, choices: tuple[str, ...] = (), **field_args: Any) -> Any:
    """A settings field with its command-line ``help`` (a command that offers it as an option reads it from
    here) and, for a text setting, its ``choices``."""
    return dataclasses.field(metadata=_meta(help, choices), **field_args)


def _meta(help: str | None, choices: tuple[str, ...]) -> dict:
    return ({HELP: help} if help is not None else {}) | ({CHOICES: tuple(choices)} if choices else {})


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]


def added_fields(cls: Any, kind: str) -> dict[str, Any]:
    """The fields of the dataclass ``cls`` added for ``kind`` files: name -> default."""
    return {f.name: _default(f) for f in dataclasses.fields(cls) if f.metadata.get(ADDED, ("",))[0] == kind}


def added_keys(cfg: Any, kind: str, prefix: str = "") -> dict[str, Any]:
    """Every field added for ``kind`` files in the settings tree ``cfg`` (an instance, walked through its
    nested settings): dotted key -> default as JSON writes it (a whole section when the section was
    added)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.metadata.get(ADDED, ("",))[0] == kind:
            value = _default(f)
            plain = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
            out[f"{prefix}{f.name}"] = json.loads(json.dumps(plain))
        elif dataclasses.is_dataclass(getattr(cfg, f.name)):
            out |= added_keys(getattr(cfg, f.name), kind, f"{prefix}{f.name}.")
    return out


def without_added_defaults(config: Any, kind: str) -> dict[str, Any]:
    """``asdict(config)`` less the fields added for ``kind`` files that are at their default."""
    later = added_fields(type(config), kind)
    return {k: v for k, v in dataclasses.asdict(config).items() if not (k in later and v == later[k])}
