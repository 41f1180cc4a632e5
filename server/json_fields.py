"""The one rule for free-form JSON fields (a job's ``config``, a segment's ``stats``).

A free-form field is stored as JSON (JSONB on PostgreSQL, JSON text on SQLite) and handed
back by several routes, so whatever is accepted must be storable on both backends and
readable back through every route. :func:`check_json_object` accepts a value only if it is

- a JSON object (``dict`` with ``str`` keys) of JSON values: objects, arrays, strings,
  numbers, booleans and null;
- nested at most :data:`MAX_DEPTH` levels deep (the object itself is level 1; a scalar
  inside it is not a level);
- at most :data:`MAX_BYTES` bytes as compact UTF-8 JSON;
- made of finite numbers only (no NaN, no infinity: JSON has neither, PostgreSQL's JSON
  refuses them and SQLite would store non-standard text), integers in the 64-bit signed
  range and other numbers of magnitude below 2**53 (PostgreSQL's JSONB gives a larger
  float back as the integer digits of its decimal form: 1e300 would come back as a
  301-digit integer, 2.781719971353679e16 as 27817199713536790, which is not the same
  double; below 2**53 every value comes back exactly);
- made of strings (keys too) without NUL characters (PostgreSQL text cannot hold them) and
  without unpaired surrogates (not Unicode, so not encodable as UTF-8).

It is applied at the HTTP boundary (:mod:`server.api.schemas`) and again by the domain
functions that write these fields (``jobs.create_job``, ``registry.register_segments``),
before anything is written. A refusal is an :class:`~server.errors.InvalidInput` naming the
field (with the path inside it) and the limit.
"""

from __future__ import annotations

import json
import math
from typing import Any

from server.errors import InvalidInput

MAX_DEPTH = 32
MAX_BYTES = 64 * 1024
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
FLOAT_LIMIT = float(2**53)

__all__ = ["MAX_BYTES", "MAX_DEPTH", "check_json_object"]


def _where(field: str, path: tuple[Any, ...]) -> str:
    out = field
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else f".{part}"
    return out


def _check_string(text: str, field: str, path: tuple[Any, ...], what: str) -> None:
    if "\x00" in text:
        raise InvalidInput(
            f"{_where(field, path)}: {what} contains a NUL character, which cannot be stored"
        )
    if not text.isascii():
        try:
            text.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise InvalidInput(
                f"{_where(field, path)}: {what} contains an unpaired surrogate "
                f"(U+{ord(text[exc.start]):04X}), which is not Unicode text"
            ) from None


def check_json_object(value: Any, field: str) -> dict[str, Any]:
    """Return ``value`` if it obeys the rule above, else raise InvalidInput naming
    ``field`` (e.g. ``"config"``, ``"segments[3].stats"``) and the limit it breaks.

    Iterative (no recursion), so a value nested far too deep is refused, not a crash.
    """
    if not isinstance(value, dict):
        raise InvalidInput(f"{field}: expected a JSON object, got {type(value).__name__}")
    # (value, path, depth of the container it is in)
    stack: list[tuple[Any, tuple[Any, ...], int]] = [(value, (), 0)]
    while stack:
        item, path, depth = stack.pop()
        if isinstance(item, dict | list):
            depth += 1
            if depth > MAX_DEPTH:
                raise InvalidInput(
                    f"{_where(field, path)}: {field} is nested more than {MAX_DEPTH} levels "
                    f"deep; the limit is {MAX_DEPTH}"
                )
            if isinstance(item, dict):
                for key, child in item.items():
                    if not isinstance(key, str):
                        raise InvalidInput(
                            f"{_where(field, path)}: key {key!r} is not a string "
                            "(JSON object keys are strings)"
                        )
                    _check_string(key, field, path, f"the key {key[:40]!r}")
                    stack.append((child, (*path, key), depth))
            else:
                stack.extend((child, (*path, i), depth) for i, child in enumerate(item))
        elif isinstance(item, str):
            _check_string(item, field, path, "the string")
        elif isinstance(item, bool) or item is None:
            continue
        elif isinstance(item, int):
            if not INT64_MIN <= item <= INT64_MAX:
                raise InvalidInput(
                    f"{_where(field, path)}: the integer {str(item)[:24]}… is outside the "
                    f"64-bit range [{INT64_MIN}, {INT64_MAX}]"
                )
        elif isinstance(item, float):
            if not math.isfinite(item):
                raise InvalidInput(
                    f"{_where(field, path)}: {item!r} is not a finite number "
                    "(JSON has no NaN or infinity)"
                )
            if abs(item) >= FLOAT_LIMIT:
                raise InvalidInput(
                    f"{_where(field, path)}: {item!r} is too large: numbers that are not "
                    f"integers must be smaller than 2**53 ({FLOAT_LIMIT:.4g}) in magnitude"
                )
        else:
            raise InvalidInput(
                f"{_where(field, path)}: a {type(item).__name__} is not a JSON value"
            )
    size = len(json.dumps(value, ensure_ascii=False, separators=(",", ":")).encode("utf-8"))
    if size > MAX_BYTES:
        raise InvalidInput(f"{field} is {size} bytes as JSON; the limit is {MAX_BYTES} bytes")
    return value
