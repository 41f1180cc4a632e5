"""Command-line flags declared on config fields: ``fapl train``'s options come from here.

A field of :class:`trainer.config.TrainConfig` (or of the :class:`trainer.sac_config.SACConfig`
fields ``fapl train`` exposes) that is a flag carries a :class:`Flag` in its metadata
(``field(default=..., metadata=flag("...", GROUP))``). :mod:`trainer.cli` builds the
options from them -- name, type, group, help -- and writes each help with the field's
default (:func:`default_text`), so ``--help`` always shows the dataclass's default.

No torch and no numba here or in the config modules: ``fapl --help`` stays light.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import MISSING, Field, dataclass
from typing import Any

__all__ = [
    "GROUPS",
    "Flag",
    "flag",
    "flag_of",
    "option",
    "default_of",
    "parse_type",
    "show",
    "default_text",
    "sizes",
]

#: Option groups of ``fapl train --help``, in the order shown.
RUN = "run"
REPLAY = "replay and updates"
HYBRID = "hybrid experience (Algorithm 1)"
PREFERENCE = "preference learning (--algo fapl | apl; Algorithms 2-3)"
SAC = "SAC"
OUTPUT = "evaluation and output"
GROUPS = (RUN, REPLAY, HYBRID, PREFERENCE, SAC, OUTPUT)


def sizes(text: str) -> tuple[int, ...]:
    """``256,256`` -> (256, 256): a tuple of ints on the command line."""
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated ints like 256,256, got {text!r}"
        ) from None


@dataclass(frozen=True)
class Flag:
    """How a config field appears on the command line."""

    help: str
    """What the option does (the default is appended in parentheses)."""
    group: str
    """One of :data:`GROUPS`."""
    default: str | None = None
    """Shown instead of the field's default: for a default of None that the config resolves
    (``--episodes``), or a bool flag's wording. None: the field's default (nothing for None)."""
    name: str | None = None
    """The option without ``--``; None: the field name with ``-`` for ``_`` (a bool field
    whose default is True: ``no-`` before it, and the option turns it off)."""
    metavar: str | None = None
    parse: Callable[[str], Any] | None = None
    """The argparse ``type``; None: from the field's annotation (int, float, str)."""
    sets: tuple[str, ...] = ()
    """Other fields of the same config the option sets to its value (``--lr``)."""


def flag(help: str, group: str, **kw: Any) -> dict[str, Flag]:
    """Field metadata making the field a flag (:class:`Flag`'s fields as keywords)."""
    if group not in GROUPS:
        raise ValueError(f"flag group must be one of {GROUPS}, got {group!r}")
    return {"flag": Flag(help, group, **kw)}


def flag_of(f: Field) -> Flag | None:
    """The :class:`Flag` of a dataclass field, or None when it is no flag."""
    return f.metadata.get("flag")


def default_of(f: Field) -> Any:
    """A dataclass field's default value (the factory called)."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    raise ValueError(f"field {f.name} has no default")


def option(f: Field) -> str:
    """The option string of a flag field, e.g. ``--num-envs`` or ``--no-progress``."""
    fl = flag_of(f)
    if fl is None:
        raise ValueError(f"field {f.name} is no flag")
    if fl.name is not None:
        return "--" + fl.name
    name = f.name.replace("_", "-")
    return f"--no-{name}" if default_of(f) is True else f"--{name}"


_TYPES: dict[str, Callable[[str], Any]] = {
    "int": int,
    "int | None": int,
    "float": float,
    "float | None": float,
    "str": str,
    "str | None": str,
}


def parse_type(f: Field) -> Callable[[str], Any]:
    """The argparse ``type`` of a (non-bool) flag field."""
    fl = flag_of(f)
    if fl is not None and fl.parse is not None:
        return fl.parse
    annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
    try:
        return _TYPES[annotation]
    except KeyError:
        raise ValueError(
            f"field {f.name}: no command-line type for {annotation!r}; give flag(parse=...)"
        ) from None


def show(value: Any) -> str:
    """A default as ``--help`` writes it (and as the option would take it back)."""
    if isinstance(value, float):
        return "inf" if value == math.inf else f"{value:g}"
    if isinstance(value, tuple | list):
        return ",".join(show(v) for v in value)
    return str(value)


def default_text(f: Field, value: Any = MISSING) -> str | None:
    """What ``--help`` shows in parentheses after a flag's help: its :attr:`Flag.default`,
    else the default ``value`` (MISSING: the field's own; None: nothing shown)."""
    fl = flag_of(f)
    if fl is not None and fl.default is not None:
        return fl.default
    if value is MISSING:
        value = default_of(f)
    return None if value is None else show(value)
