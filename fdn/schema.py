"""One way to validate configuration tables (TOML files, overrides, checkpoint configs).

A schema is a :class:`Table` of named :class:`Field` s. :func:`check` walks a parsed TOML
table against it and returns the normalised values (ints as int, numbers as float, ranges
and subsets as tuples, defaults filled in); every problem raises :class:`ConfigError` with
one line that names the file and the field::

    FILE: model.num_layers: must be one of 18, 50 (got 34)
    FILE: street.lane_width_m: must be a number in [2.5, 4.5] (got "wide")
    FILE: traffic.oncoming_carz: unknown key (known: parked_occupancy, ...)
    FILE: ego.brake_s: missing

Values in messages are written as TOML writes them (strings quoted, true/false), so
the message shows what to type. Used by fdn.config (training), synth.presets (scene
presets) and synth.dataset (dataset configs).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from fdn.errors import UserError

__all__ = [
    "ConfigError",
    "config_error",
    "Field",
    "Int",
    "Float",
    "Bool",
    "Str",
    "Choice",
    "Range",
    "Subset",
    "List",
    "Table",
    "Dict",
    "check",
    "check_value",
    "read_toml",
    "show",
]

_MISSING: Any = object()


class ConfigError(UserError, ValueError):
    """A configuration value is invalid: ``"SOURCE: FIELD: what is wrong (got VALUE)"``."""


def config_error(source: str, name: str, message: str) -> ConfigError:
    """The project's one-line configuration error: ``SOURCE: NAME: MESSAGE``."""
    return ConfigError(f"{source}: {name}: {message}" if name else f"{source}: {message}")


def show(value: Any) -> str:
    """A value as TOML writes it: strings quoted, true/false, lists in brackets."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {show(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _num(x: float) -> str:
    return repr(int(x)) if isinstance(x, float) and x.is_integer() and abs(x) < 1e15 else repr(x)


class _Invalid(Exception):
    """Raised by Field.convert_value: the message after ``FIELD:`` (and the field, for list items)."""

    def __init__(self, message: str, name: str | None = None) -> None:
        super().__init__(message)
        self.name = name


@dataclass(frozen=True)
class Field:
    """One value: its type, allowed values and default (``required`` when it has none).

    ``kind``: "int", "float", "bool", "str", "range", "subset", "list", "table", "dict", "any".
    ``lo``/``hi`` bound numbers (and the ends of ranges); ``lo_open``/``hi_open`` make a
    bound exclusive; ``choices`` restricts to a set; ``multiple_of`` for ints; ``item`` the
    field of list items or dict values; ``lengths`` the allowed list lengths; ``fields`` a
    table's fields; ``keys`` the allowed keys of a dict (None: any); ``convert`` an extra
    converter (ValueError/UserError message -> the one-line error).
    """

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    multiple_of: int | None = None
    item: "Field | None" = None
    lengths: tuple[int, ...] | None = None
    min_length: int = 0
    unique: bool = False
    fields: Mapping[str, "Field"] | None = None
    keys: tuple[str, ...] | None = None
    default: Any = _MISSING
    convert: Callable[[Any], Any] | None = None

    @property
    def required(self) -> bool:
        return self.default is _MISSING

    # -------------------------------------------------------------- description
    def _bounds(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {_num(self.hi)}"
        return ""

    def _in_bounds(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        if self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi):
            return False
        return True

    def expected(self) -> str:
        """What a valid value looks like ("an integer in [1, 3]", "one of 18, 50", ...)."""
        if self.choices is not None and self.kind != "subset":
            return "one of " + ", ".join(show(c) for c in self.choices)
        bounds = self._bounds()
        if self.kind == "int":
            text = "an integer" + (f" {bounds}" if bounds.startswith(("<", ">")) else f" in {bounds}" if bounds else "")
            return text + (f" and a multiple of {self.multiple_of}" if self.multiple_of else "")
        if self.kind == "float":
            return "a number" + (f" {bounds}" if bounds.startswith(("<", ">")) else f" in {bounds}" if bounds else "")
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a string"
        if self.kind == "range":
            return f"[min, max] with {_num(self.lo)} <= min <= max <= {_num(self.hi)}"
        if self.kind == "subset":
            return "a non-empty list from " + ", ".join(show(c) for c in self.choices or ())
        if self.kind == "list":
            what = "a list"
            if self.lengths is not None:
                what += " of " + " or ".join(str(n) for n in self.lengths) + " items"
            elif self.min_length:
                what = "a non-empty list" if self.min_length == 1 else f"a list of >= {self.min_length} items"
            if self.item is not None and self.item.kind != "any":
                what += " (each " + self.item.expected() + ")"
            return what
        if self.kind in ("table", "dict"):
            return "a table"
        return "a value"

    # -------------------------------------------------------------- checking
    def convert_value(self, value: Any, name: str) -> Any:
        """Normalised value, or raise _Invalid (the message after ``NAME:``)."""
        bad = _Invalid(f"must be {self.expected()} (got {show(value)})")
        kind = self.kind
        is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if kind == "int":
            if not isinstance(value, int) or isinstance(value, bool):
                raise bad
            out: Any = int(value)
        elif kind == "float":
            if not is_number or not math.isfinite(value):
                raise bad
            out = float(value)
        elif kind == "bool":
            if not isinstance(value, bool):
                raise bad
            out = value
        elif kind == "str":
            if not isinstance(value, str):
                raise bad
            out = value
        elif kind == "range":
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
                  and self.lo <= value[0] <= value[1] <= self.hi)  # type: ignore[operator]
            if not ok:
                raise bad
            return (float(value[0]), float(value[1]))
        elif kind == "subset":
            if not isinstance(value, list) or not value or any(v not in (self.choices or ()) for v in value):
                raise bad
            return tuple(value)
        elif kind == "list":
            if not isinstance(value, (list, tuple)):
                raise bad
            if self.lengths is not None and len(value) not in self.lengths or len(value) < self.min_length:
                raise bad
            if self.item is not None:
                items = []
                for i, v in enumerate(value):
                    try:
                        items.append(self.item.convert_value(v, f"{name}[{i}]"))
                    except _Invalid as e:
                        raise _Invalid(str(e), e.name or f"{name}[{i}]") from None
                value = items
            if self.unique and len(set(map(repr, value))) != len(value):
                raise _Invalid(f"must not repeat a value (got {show(value)})")
            out = list(value)
        elif kind in ("table", "dict"):
            if not isinstance(value, dict):
                raise bad
            out = value  # checked by check() (needs the source for nested names)
        else:
            out = value
        if self.choices is not None and kind != "subset" and out not in self.choices:
            raise bad
        if kind in ("int", "float") and not self._in_bounds(out):
            raise bad
        if kind == "int" and self.multiple_of and out % self.multiple_of:
            raise bad
        if self.convert is not None:
            try:
                out = self.convert(out)
            except (ValueError, UserError) as e:
                raise _Invalid(str(e)) from None
        return out


def Int(lo: int | None = None, hi: int | None = None, *, default: Any = _MISSING, multiple_of: int | None = None,
        lo_open: bool = False, hi_open: bool = False) -> Field:
    """A TOML integer (not a bool, not a float) within [lo, hi]."""
    return Field("int", lo, hi, lo_open, hi_open, multiple_of=multiple_of, default=default)


def Float(lo: float | None = None, hi: float | None = None, *, default: Any = _MISSING,
          lo_open: bool = False, hi_open: bool = False) -> Field:
    """A finite number (a TOML integer is accepted and becomes a float) within the bounds."""
    return Field("float", lo, hi, lo_open, hi_open, default=default)


def Bool(*, default: Any = _MISSING) -> Field:
    return Field("bool", default=default)


def Str(*, default: Any = _MISSING, convert: Callable[[Any], Any] | None = None) -> Field:
    return Field("str", default=default, convert=convert)


def Choice(*choices: Any, default: Any = _MISSING) -> Field:
    """One of `choices` (their type gives the field's type)."""
    kind = "int" if all(isinstance(c, int) and not isinstance(c, bool) for c in choices) else \
        "bool" if all(isinstance(c, bool) for c in choices) else "str"
    return Field(kind, choices=tuple(choices), default=default)


def Range(lo: float, hi: float, *, default: Any = _MISSING) -> Field:
    """``[a, b]`` with lo <= a <= b <= hi -> (float(a), float(b))."""
    return Field("range", lo, hi, default=default)


def Subset(*choices: Any, default: Any = _MISSING) -> Field:
    """A non-empty list of values from `choices` -> tuple."""
    return Field("subset", choices=tuple(choices), default=default)


def List(item: Field | None = None, *, lengths: Sequence[int] | None = None, min_length: int = 0,
         unique: bool = False, default: Any = _MISSING) -> Field:
    return Field("list", item=item, lengths=None if lengths is None else tuple(lengths), min_length=min_length,
                 unique=unique, default=default)


def Table(fields: Mapping[str, Field], *, default: Any = _MISSING) -> Field:
    """A table with exactly these keys (missing required ones and unknown ones are errors)."""
    return Field("table", fields=dict(fields), default=default)


def Dict(item: Field, *, keys: Sequence[str] | None = None, min_length: int = 0, default: Any = _MISSING) -> Field:
    """A table of free-form (or `keys`-restricted) names, each value checked by `item`."""
    return Field("dict", item=item, keys=None if keys is None else tuple(keys), min_length=min_length,
                 default=default)


def check_value(spec: Field, value: Any, source: str, name: str) -> Any:
    """One value against its field: the normalised value, or ConfigError ``SOURCE: NAME: ...``."""
    try:
        out = spec.convert_value(value, name)
    except _Invalid as e:
        raise config_error(source, e.name or name, str(e)) from None
    if spec.kind == "table":
        return check(out, spec.fields or {}, source, prefix=name)
    if spec.kind == "dict":
        if len(out) < spec.min_length:
            raise config_error(source, name, f"must be a table with at least {spec.min_length} entr"
                               f"{'y' if spec.min_length == 1 else 'ies'} (got {show(out)})")
        result = {}
        for key, v in out.items():
            sub = f"{name}.{key}" if name else key
            if spec.keys is not None and key not in spec.keys:
                raise config_error(source, sub, f"unknown key (known: {', '.join(spec.keys)})")
            result[key] = check_value(spec.item, v, source, sub) if spec.item is not None else v
        return result
    return out


def check(table: Mapping[str, Any], fields: Mapping[str, Field], source: str, prefix: str = "") -> dict[str, Any]:
    """Check a table against its fields -> {key: normalised value} (defaults filled in).

    `prefix` names the table in messages ("model" -> "model.num_layers"). Unknown keys,
    missing required keys and invalid values raise ConfigError.
    """
    if not isinstance(table, Mapping):
        raise config_error(source, prefix, f"must be a table (got {show(table)})")
    out: dict[str, Any] = {}
    for key in table:
        if key not in fields:
            raise config_error(source, f"{prefix}.{key}" if prefix else str(key),
                               f"unknown key (known: {', '.join(fields)})")
    for key, spec in fields.items():
        name = f"{prefix}.{key}" if prefix else key
        if key in table:
            out[key] = check_value(spec, table[key], source, name)
        elif spec.required:
            raise config_error(source, name, "missing" + (" table" if spec.kind == "table" else ""))
        else:
            out[key] = spec.default
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is a one-line ConfigError."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a TOML file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
