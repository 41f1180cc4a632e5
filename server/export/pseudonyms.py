"""Rater pseudonyms: ``"r_" + hex(HMAC-SHA256(salt, str(rater_id)))[:16]``.

With a deployment salt (``--pseudonym-salt`` / ``FAPL_PSEUDONYM_SALT``) a rater has the same
pseudonym in every export of that deployment; without one a random salt is drawn per export
and thrown away, so pseudonyms are stable within one export only and cannot be linked across
exports. The salt is never written anywhere; without it, a pseudonym cannot be tied back to
a rater id even though ids are small integers.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from collections.abc import Mapping
from typing import Any

PSEUDONYM_SALT_ENV = "FAPL_PSEUDONYM_SALT"


def pseudonym(rater_id: Any, salt: bytes) -> str:
    """A rater's pseudonym: ``"r_"`` + the first 16 hex digits of HMAC-SHA256(salt, id).

    64 bits: collisions among even a million raters have probability ~3e-8.
    """
    if not isinstance(salt, bytes | bytearray):
        raise ValueError(f"the pseudonym salt must be bytes, got {type(salt).__name__}")
    if len(salt) < 16:
        # The salt is a secret: name its length, never its value.
        raise ValueError(f"the pseudonym salt must be at least 16 bytes, got {len(salt)}")
    digest = hmac.new(bytes(salt), str(rater_id).encode(), hashlib.sha256).hexdigest()
    return "r_" + digest[:16]


class Pseudonyms:
    """``pseudonyms(rater_id)``: the pseudonym under one salt, each computed once."""

    def __init__(self, salt: bytes) -> None:
        pseudonym(0, salt)  # checks the salt now, not at the first row
        self._salt = salt
        self._names: dict[int, str] = {}

    def __call__(self, rater_id: int) -> str:
        name = self._names.get(rater_id)
        if name is None:
            name = self._names[rater_id] = pseudonym(rater_id, self._salt)
        return name


def new_salt() -> bytes:
    """A fresh random per-export salt (32 bytes, from the OS CSPRNG)."""
    return secrets.token_bytes(32)


def salt_from_env(environ: Mapping[str, str] | None = None) -> bytes | None:
    """The deployment pseudonym salt from ``FAPL_PSEUDONYM_SALT`` (None when unset/empty)."""
    raw = (os.environ if environ is None else environ).get(PSEUDONYM_SALT_ENV, "")
    if not raw:
        return None
    salt = raw.encode("utf-8")
    if len(salt) < 16:
        raise ValueError(
            f"{PSEUDONYM_SALT_ENV} must be at least 16 characters (a long random secret), "
            f"got {len(salt)}"
        )
    return salt


def pseudonym_info(deployment_salt: bool) -> dict[str, str]:
    """How the export's pseudonyms were made (for its metadata)."""
    return {
        "scheme": 'rater = "r_" + first 16 hex digits of HMAC-SHA256(salt, str(rater_id))',
        "scope": "deployment" if deployment_salt else "export",
        "note": "deployment: the same rater has the same pseudonym in every export made with "
        f"this deployment's {PSEUDONYM_SALT_ENV}; export: a random salt drawn for this export "
        "only, so pseudonyms cannot be linked across exports. The salt is never exported.",
    }
