"""Settings as dotted keys: ``--set KEY=VALUE`` over a tree of settings dataclasses (``table.gamma``,
``training.max_epochs``), the same rule for every command that takes it. No JAX, nothing of mpen."""

from __future__ import annotations

import dataclasses
import difflib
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
    try:
        parsed = parse_value(value, current)
    except ValueError as e:
        kind = "true or false" if isinstance(current, bool) else a_kind(type(current).__name__)
        raise ValueError(f"setting {full!r} expects {kind}, got {value!r}") from e
    return dataclasses.replace(cfg, **{head: parsed})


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
