"""Reading a request's JSON body: one parser whose refusals say what was wrong.

Every route with a JSON body reads it through :func:`parse_json_body` (the routers'
:class:`~server.api.deps.StrictRoute` hands FastAPI a :class:`JSONBodyRequest`). What it
refuses, and how:

- a non-empty body sent without ``Content-Type: application/json`` (or another ``…+json``
  type), or with a charset other than UTF-8: **415**, naming the content type received;
- a body that is not UTF-8: **400**, naming the first bad byte and its offset;
- text that is not JSON (syntax, a byte-order mark): **400**, with the parser's message and
  position;
- ``NaN``, ``Infinity``, ``-Infinity`` (Python's parser accepts them, JSON has none) and
  numbers beyond what a 64-bit float or integer holds (``1e400``, a 5,000-digit integer):
  **400**, naming the number;
- nesting deeper than the parser can follow: **400** saying so;
- a string with an unpaired surrogate escape (``"\\ud800"``: valid JSON syntax, not
  Unicode, so no database can store it): **400**.

Whatever is refused here is refused before any handler runs, so nothing is written; the
route authenticates the caller first, so a request without a valid token gets its 401 (or
403) whatever its body.
"""

from __future__ import annotations

import json
import math
from email.message import Message
from typing import Any

from starlette.requests import Request

from server.errors import BadRequest, UnsupportedMediaType

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def _short(text: str, n: int = 24) -> str:
    return text if len(text) <= n else f"{text[:n]}…"


def _constant(name: str) -> Any:
    raise BadRequest(f"the request body is not valid JSON: {name} is not a number in JSON")


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise BadRequest(
            f"the number {_short(text)} in the request body is too large: beyond the range "
            "of a 64-bit float (about ±1.8e308)"
        )
    return value


def _int(text: str) -> int:
    digits = len(text.lstrip("-"))
    # Checked on the length first: int() of a 5,000-digit string is refused by Python
    # itself (and costs quadratic time below that).
    if digits > 19 or not INT64_MIN <= (value := int(text)) <= INT64_MAX:
        raise BadRequest(
            f"the integer {_short(text)} ({digits} digits) in the request body is too large: "
            f"integers must lie in the 64-bit range [{INT64_MIN}, {INT64_MAX}]"
        )
    return value


def _unpaired_surrogate(value: Any) -> str | None:
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            for ch in item:
                if 0xD800 <= ord(ch) <= 0xDFFF:
                    return f"\\u{ord(ch):04x}"
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return None


def parse_json_body(body: bytes) -> Any:
    """The JSON value of a request body, or BadRequest (400) saying what is wrong."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadRequest(
            f"the request body is not UTF-8: byte 0x{body[exc.start]:02x} at offset "
            f"{exc.start} cannot start or continue a UTF-8 character"
        ) from None
    try:
        value = json.loads(text, parse_constant=_constant, parse_float=_float, parse_int=_int)
    except json.JSONDecodeError as exc:
        raise BadRequest(
            f"the request body is not valid JSON: {exc.msg} at line {exc.lineno} column "
            f"{exc.colno} (character {exc.pos})"
        ) from None
    except RecursionError:
        raise BadRequest(
            "the request body is nested too deeply to parse (hundreds of levels); no field "
            "of this API nests deeper than 32 levels"
        ) from None
    # Surrogates reach a parsed string only through \\u escapes; a valid pair was already
    # combined into one character, so any left is unpaired.
    if "\\u" in text and (bad := _unpaired_surrogate(value)) is not None:
        raise BadRequest(
            f"the request body has a string with the unpaired surrogate {bad}, which is not "
            "Unicode text and cannot be stored"
        )
    return value


def check_content_type(value: str | None) -> None:
    """Refuse (415) a body whose Content-Type is not JSON in UTF-8."""
    if not value:
        raise UnsupportedMediaType(
            "the request has a body but no Content-Type: send it as application/json"
        )
    message = Message()
    message["content-type"] = value
    subtype = message.get_content_subtype()
    if message.get_content_maintype() != "application" or not (
        subtype == "json" or subtype.endswith("+json")
    ):
        raise UnsupportedMediaType(
            f"Content-Type {_short(value, 80)!r} is not JSON: send the body as application/json"
        )
    charset = message.get_param("charset")
    if isinstance(charset, str) and charset.lower() not in ("utf-8", "utf8"):
        raise UnsupportedMediaType(
            f"Content-Type {_short(value, 80)!r}: JSON bodies must be UTF-8, not {charset!r}"
        )


class JSONBodyRequest(Request):
    """A request whose body FastAPI reads with :func:`parse_json_body` (parsed once)."""

    async def json(self) -> Any:
        if not hasattr(self, "_fapl_json"):
            self._fapl_json = parse_json_body(await self.body())
        return self._fapl_json

    async def check_body(self) -> None:
        """Read and parse the body now (if any), raising the errors above."""
        body = await self.body()
        if body:
            check_content_type(self.headers.get("content-type"))
            await self.json()
