"""Nested configuration dataclasses: dotted overrides, dict round trips and command-line values.

Every configuration of the project is a tree of dataclasses. One field is named by its dotted path
from the root, the same name in Python and on the command line:

```python
cfg = with_overrides(SharedAutonomyConfig(), {"authority.rho_min": 0.2, "sampler.kind": "ddpm"})
```
```bash
dsafe benchmark --set authority.rho_min=0.2 --set sampler.kind=ddpm
```

Values given as text (``--set``) are parsed as JSON when they parse (``0.5``, ``true``, ``null``,
``[1, 2]``), as the bare string otherwise, and then checked against the field's type annotation.
Each dataclass validates its own ranges in ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterator, Mapping
from typing import Any


def is_config(obj: Any) -> bool:
    """Whether ``obj`` is a dataclass instance or class (a node of a configuration tree)."""
    return dataclasses.is_dataclass(obj)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def to_dict(config: Any) -> dict[str, Any]:
    """The tree as plain JSON-ready values (tuples become lists)."""

    def plain(v: Any) -> Any:
        if is_config(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(config)


def from_dict(cls: type, data: Mapping[str, Any], path: str = "") -> Any:
    """Build ``cls`` from a (partial) nested mapping; fields it omits keep their defaults.

    Raises:
        ValueError: an unknown field (named by its dotted path) or a value of the wrong type.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{path or cls.__name__}: expected a mapping of fields, got {type(data).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{path}." if path else ""
        raise ValueError(f"unknown configuration field(s) {[where + u for u in unknown]}; "
                         f"{cls.__name__} has {sorted(names)}")
    kwargs = {}
    for name, value in data.items():
        full = f"{path}.{name}" if path else name
        kwargs[name] = _value_for(hints[name], value, full)
    return cls(**kwargs)


def _value_for(annotation: Any, value: Any, name: str) -> Any:
    target = _dataclass_in(annotation)
    if target is not None and isinstance(value, Mapping):
        return from_dict(target, value, name)
    return coerce(value, annotation, name)


def _dataclass_in(annotation: Any) -> type | None:
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        return annotation
    return None


def coerce(value: Any, annotation: Any, name: str) -> Any:
    """``value`` as the type ``annotation`` asks for (``int`` from ``1.0`` only when it is whole, ...).

    Raises:
        ValueError: naming the field, the value and the expected type.
    """
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return coerce(value, arm, name)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if len(errors) == 1 else f"{name}: {value!r} matches none of {annotation}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{name}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        return tuple(coerce(v, inner, f"{name}[{i}]") for i, v in enumerate(value))
    if annotation is Any:
        return value
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"{name}: expected true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
        return int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ValueError(f"{name}: expected a string, got {value!r}")
        return value
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        raise ValueError(f"{name}: expected a {annotation.__name__} or a mapping of its fields, got {value!r}")
    return value


def leaves(config_or_cls: Any, prefix: str = "") -> Iterator[tuple[str, Any, dataclasses.Field]]:
    """Every leaf field as ``(dotted name, annotation, dataclass field)``, depth first."""
    cls = config_or_cls if isinstance(config_or_cls, type) else type(config_or_cls)
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        name = f"{prefix}{f.name}"
        sub = _dataclass_in(hints[f.name])
        if sub is not None:
            yield from leaves(sub, name + ".")
        else:
            yield name, hints[f.name], f


def field_docs(cls: type, prefix: str = "") -> dict[str, str]:
    """The ``Attributes:`` entries of the tree's docstrings, by dotted field name (one line each)."""
    out: dict[str, str] = {}
    entries = _attribute_docs(cls.__doc__ or "")
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        name = f"{prefix}{f.name}"
        sub = _dataclass_in(hints[f.name])
        if sub is not None:
            out.update(field_docs(sub, name + "."))
        elif f.name in entries:
            out[name] = entries[f.name]
    return out


def _attribute_docs(doc: str) -> dict[str, str]:
    """``name: text`` entries of a Google-style ``Attributes:`` section, continuation lines joined."""
    entries: dict[str, str] = {}
    lines = doc.expandtabs().splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return entries
    indent, current = None, None
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        width = len(line) - len(line.lstrip())
        if indent is None:
            indent = width
        if width < indent:
            break
        if width == indent and ":" in line:
            names, _, text = line.strip().partition(":")
            current = [n.strip() for n in names.split(",")]
            for n in current:
                entries[n] = text.strip()
        elif current:
            for n in current:
                entries[n] += " " + line.strip()
    return entries


def get_field(config: Any, name: str) -> Any:
    """The value of the dotted field ``name``."""
    node = config
    for part in name.split("."):
        if not is_config(node) or part not in {f.name for f in dataclasses.fields(node)}:
            raise ValueError(f"unknown configuration field {name!r}")
        node = getattr(node, part)
    return node


def with_overrides(config: Any, overrides: Mapping[str, Any]) -> Any:
    """A copy of ``config`` with each dotted field of ``overrides`` replaced (values coerced to the field type).

    Raises:
        ValueError: an unknown field, a value of the wrong type, or one outside the field's range.
    """
    nested: dict[str, Any] = {}
    for name, value in overrides.items():
        node = nested
        parts = name.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"configuration field {name!r} is set both as a value and as a section")
        node[parts[-1]] = value
    return _merge(config, nested, "")


def _merge(config: Any, changes: Mapping[str, Any], path: str) -> Any:
    hints = _hints(type(config))
    names = {f.name for f in dataclasses.fields(config)}
    updates = {}
    for name, value in changes.items():
        full = f"{path}.{name}" if path else name
        if name not in names:
            raise ValueError(f"unknown configuration field {full!r}; {type(config).__name__} has {sorted(names)}")
        current = getattr(config, name)
        if is_config(current) and isinstance(value, Mapping):
            updates[name] = _merge(current, value, full)
        else:
            updates[name] = _value_for(hints[name], value, full)
    try:
        return dataclasses.replace(config, **updates)
    except TypeError as e:
        raise ValueError(f"{path or type(config).__name__}: {e}") from e


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"section.field=value"`` as ``(name, value)``; the value parsed as JSON when it parses."""
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"expected NAME=VALUE (e.g. authority.rho_min=0.2), got {text!r}")
    try:
        value = json.loads(raw)
    except ValueError:
        value = raw
    return name, value


def parse_assignments(texts: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Several ``NAME=VALUE`` texts as an overrides mapping (a later one wins)."""
    return dict(parse_assignment(t) for t in texts)


def check_counts(config: Any, *names: str) -> None:
    """ValueError naming the first of the fields ``names`` of ``config`` that is not an integer >= 1."""
    for name in names:
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
