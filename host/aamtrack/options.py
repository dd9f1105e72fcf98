"""Option dataclasses as the one source of truth: each field carries its kind, its help and its
flag, so that the library checks a value where it is set and the command line builds its flags,
defaults and help from the same fields.

An option is declared with :func:`option`; an options dataclass calls :func:`check_fields` in
``__post_init__`` and gets overrides by keyword through :func:`with_overrides`, which rejects a
misspelt name instead of dropping it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Callable

from .errors import InputError


@dataclass(frozen=True)
class Kind:
    """A kind of option value: ``integer`` or not, the ``test`` it must pass, and ``what`` it
    is, in words, for messages."""

    integer: bool
    test: Callable[[float], bool]
    what: str

    def check(self, value, name: str):
        """``value`` as this kind (an ``int`` or a ``float``), or :class:`InputError` naming ``name``."""
        if isinstance(value, bool) or not isinstance(value, Real):
            raise InputError(f"{name} must be {self.what}, got {value!r}")
        if self.integer:
            if not isinstance(value, Integral) and not (math.isfinite(value) and value == int(value)):
                raise InputError(f"{name} must be {self.what}, got {value!r}")
            value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise InputError(f"{name} must be {self.what}, got {value!r}")
        if not self.test(value):
            raise InputError(f"{name} must be {self.what}, got {value!r}")
        return value

    def parse(self, text: str):
        """A command-line value: ``text`` as this kind, or :class:`InputError`."""
        try:
            value = int(text) if self.integer else float(text)
        except ValueError:
            raise InputError(f"expected {'an integer' if self.integer else 'a number'}, got {text!r}") from None
        return self.check(value, "it")


COUNT = Kind(True, lambda v: v >= 1, "a whole number of at least 1")
ITERATIONS = Kind(True, lambda v: v >= 0, "a whole number of at least 0")
SEED = Kind(True, lambda v: v >= 0, "a whole number of at least 0")
POSITIVE = Kind(False, lambda v: v > 0, "a positive number")
NON_NEGATIVE = Kind(False, lambda v: v >= 0, "a non-negative number")
FRACTION = Kind(False, lambda v: 0 < v <= 1, "a number in (0, 1]")
AT_LEAST_ONE = Kind(False, lambda v: v >= 1, "a number of at least 1")
#: The choices of a switch (the command line writes them ``on`` and ``off``).
ON_OFF = (True, False)


def parse_switch(text: str) -> bool:
    """A switch's command-line value: on/off, yes/no, true/false or 1/0."""
    t = text.strip().lower()
    if t in ("on", "yes", "true", "1"):
        return True
    if t in ("off", "no", "false", "0"):
        return False
    raise InputError(f"expected on or off, got {text!r}")


def option(default, help: str, kind: Kind | None = None, choices: tuple | None = None, flag: str | None = None,
           metavar: str | None = None, default_text: str | None = None):
    """A dataclass field with what the library and the command line need to know of it.

    default : the value when not given; ``None`` for a default derived at run time, which
        ``default_text`` then describes (``"2% of the object size"``).
    help : what it is, with its units, without the default (the command line appends it).
    kind : a :class:`Kind`, or ``choices``: the values it may take. flag : the command-line flag
        (default ``--`` and the field name with dashes). metavar : the flag's value name.
    """
    return dataclasses.field(default=default, metadata={"help": help, "kind": kind, "choices": choices, "flag": flag,
                                                        "metavar": metavar, "default_text": default_text})


def check_fields(obj) -> None:
    """Check every field of an options dataclass instance against its kind or choices
    (``None`` passes where it is the default); frozen instances are updated in place."""
    for f in dataclasses.fields(obj):
        meta = f.metadata
        value = getattr(obj, f.name)
        if value is None and f.default is None:
            continue
        if meta.get("kind") is not None:
            object.__setattr__(obj, f.name, meta["kind"].check(value, f.name))
        elif meta.get("choices") is ON_OFF and not isinstance(value, bool):
            raise InputError(f"{f.name} must be True or False, got {value!r}")
        elif meta.get("choices") is not None and value not in meta["choices"]:
            raise InputError(f"{f.name} must be one of {', '.join(map(str, meta['choices']))}, got {value!r}")


def with_overrides(options, cls, overrides: dict):
    """``options`` (an instance of ``cls``, or ``None`` for its defaults) with the fields in
    ``overrides`` replaced; a name that is not a field of ``cls`` is a ``TypeError``."""
    base = cls() if options is None else options
    if not isinstance(base, cls):
        raise TypeError(f"options must be {cls.__name__}, got {type(options).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown option(s) {', '.join(map(repr, unknown))} for {cls.__name__}; "
                        f"its options are {', '.join(sorted(names))}")
    return dataclasses.replace(base, **overrides) if overrides else base


def flag_of(f: dataclasses.Field) -> str:
    """The command-line flag of an option field."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def describe_default(f: dataclasses.Field) -> str:
    """The default of an option field in words, for help texts."""
    if f.default is None:
        return f.metadata.get("default_text") or "derived from the model"
    if f.metadata.get("choices") is ON_OFF:
        return "on" if f.default else "off"
    return str(f.default)
