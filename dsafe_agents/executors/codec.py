"""A job result as one ``.npz`` file: its structure as JSON, its numpy arrays beside it, nothing pickled.

Encoded exactly (decoding gives back an equal value of the same types): ``None``, ``bool``, ``int``,
``float`` (NaN and ±inf included), ``str``, ``list``, ``tuple``, ``dict`` (any keys of these types),
numpy arrays (any non-object dtype) and numpy scalars. Anything else is refused with a
:class:`TypeError` naming where in the result it sits.
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np

JSON_ENTRY = "__json__"
# Tags of the JSON objects that stand for the values JSON has no form of; a plain dict never uses a
# key starting with "__" (such a dict is written in the tagged form), so the tags are unambiguous.
_TUPLE, _DICT, _ARRAY, _SCALAR = "__tuple__", "__dict__", "__ndarray__", "__npscalar__"
_TAGS = (_TUPLE, _DICT, _ARRAY, _SCALAR)
_PLAIN = (bool, int, float, str)


def _encode(value: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    if isinstance(value, np.generic) or type(value) is np.ndarray:
        if value.dtype.hasobject:
            raise TypeError(f"{where}: numpy value of object dtype cannot be stored; convert it to plain values")
        name = f"a{len(arrays)}"
        arrays[name] = np.asarray(value)
        return {_SCALAR if isinstance(value, np.generic) else _ARRAY: name}
    if value is None or type(value) in _PLAIN:  # exact types: a subclass (an IntEnum, say) would come back changed
        return value
    if type(value) is list:
        return [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]
    if type(value) is tuple:
        return {_TUPLE: [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]}
    if type(value) is dict:
        plain = all(type(k) is str and not k.startswith("__") for k in value)
        if plain:
            return {k: _encode(v, arrays, f"{where}[{k!r}]") for k, v in value.items()}
        return {_DICT: [[_encode(k, arrays, f"{where} key {k!r}"), _encode(v, arrays, f"{where}[{k!r}]")]
                        for k, v in value.items()]}
    raise TypeError(f"{where}: a value of type {type(value).__name__} cannot be stored in a job store; "
                    f"return None, bool, int, float, str, list, tuple, dict, numpy arrays or numpy scalars")


def _decode(value: Any, arrays: Any) -> Any:
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    if not isinstance(value, dict):
        return value
    if len(value) == 1 and next(iter(value)) in _TAGS:
        tag, inner = next(iter(value.items()))
        if tag == _TUPLE:
            return tuple(_decode(v, arrays) for v in inner)
        if tag == _DICT:
            return {_decode(k, arrays): _decode(v, arrays) for k, v in inner}
        arr = arrays[inner]
        return arr[()] if tag == _SCALAR else arr
    return {k: _decode(v, arrays) for k, v in value.items()}


def dumps(value: Any, *, where: str = "result") -> bytes:
    """``value`` as the bytes of one ``.npz`` file (raises TypeError for what cannot be stored)."""
    arrays: dict[str, np.ndarray] = {}
    tree = _encode(value, arrays, where)
    text = json.dumps(tree, allow_nan=True, ensure_ascii=False)
    buf = io.BytesIO()
    np.savez(buf, **{JSON_ENTRY: np.frombuffer(text.encode("utf-8"), dtype=np.uint8)}, **arrays)
    return buf.getvalue()


def loads(data: bytes | io.BufferedIOBase) -> Any:
    """The value that :func:`dumps` wrote (no pickle is ever loaded)."""
    src = io.BytesIO(data) if isinstance(data, bytes) else data
    with np.load(src, allow_pickle=False) as npz:
        tree = json.loads(npz[JSON_ENTRY].tobytes().decode("utf-8"))
        arrays = {name: npz[name] for name in npz.files if name != JSON_ENTRY}
    return _decode(tree, arrays)
