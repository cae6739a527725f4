"""Checks at the door: argparse types and value checks whose errors are one line naming the range.

``argparse`` already prefixes a type's error with the flag (``argument --length: ...``), so
the types here only say what is allowed. Every number is checked finite: ``inf`` and ``nan``
parse as floats in Python and would otherwise switch a bound off silently.

Beside the argparse types: :class:`OneLineParser` (usage errors as one line, no usage
block), :func:`param_number` and :func:`as_bool` for ROS node parameters (a ValueError that
names ``~param``), and :func:`override` / :func:`check_config` for ``--set KEY=VALUE``: the
whole config is built before any work and a value pydantic refuses is blamed on the override
that set it, with what the field allows.

Pure Python: no ROS, no numpy (PyYAML for ``--set`` values; pydantic's errors are read, not imported).
"""

from __future__ import annotations

import argparse
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, NoReturn


def number(kind: type = float, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
           lt: float | None = None, off: float | None = None, off_means: str = "off") -> Callable[[str], float | int]:
    """An argparse type: a finite ``kind`` (float or int) inside the given bounds.

    ``off`` is a documented value that means "off" (for example 0 for "no limit"); it is
    accepted outside the bounds. ``off_means`` says what it means in the error ("all cores").
    """
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if off is not None and value == off:
            return value
        if not math.isfinite(float(value)):
            raise argparse.ArgumentTypeError(f"{text!r} must be finite")
        problem = out_of_range(float(value), gt=gt, ge=ge, le=le, lt=lt)
        if problem:
            hint = f" ({off:g} means {off_means})" if off is not None else ""
            raise argparse.ArgumentTypeError(f"{text} {problem}{hint}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its "invalid <type> value" fallback
    return parse


def out_of_range(value: float, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
                 lt: float | None = None) -> str:
    """Why ``value`` is outside the bounds ("must be > 0"), or "" when it is inside."""
    if gt is not None and not value > gt:
        return f"must be > {gt:g}"
    if ge is not None and not value >= ge:
        return f"must be >= {ge:g}"
    if lt is not None and not value < lt:
        return f"must be < {lt:g}"
    if le is not None and not value <= le:
        return f"must be <= {le:g}"
    return ""


def existing_file(text: str) -> Path:
    """An argparse type: a path to an existing regular file."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a regular file")
    return p


# ----------------------------------------------------------------------------- one-line usage errors


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (no usage block), in the form of
    the program's other errors: ``ltr2: error: argument --length: -5 must be >= 10 (see ltr2
    sim record --help)``. Subparsers made by ``add_subparsers`` inherit the class."""

    def error(self, message: str) -> NoReturn:
        program = self.prog.split()[0] if self.prog.strip() else "error"
        self.exit(2, f"{program}: error: {one_line(message)} (see {self.prog} --help)\n")


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


# ----------------------------------------------------------------------------- node parameters


_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")


def as_bool(value: object, name: str = "") -> bool:
    """A boolean parameter as ROS gives it (a bool, 0/1, or a string from a launch argument).

    Anything else (``"maybe"``, 2, 0.5) raises ValueError naming ``name`` (e.g. ``~overwrite``).
    """
    if isinstance(value, bool):
        return value
    if isinstance(value, str):
        s = value.strip().lower()
        if s in _TRUE:
            return True
        if s in _FALSE:
            return False
    elif isinstance(value, int | float) and value in (0, 1):
        return bool(value)
    where = f"{name} " if name else ""
    raise ValueError(f"{where}must be true or false, got {value!r}")


def param_number(name: str, value: object, kind: type = float, *, gt: float | None = None,
                 ge: float | None = None, le: float | None = None, lt: float | None = None,
                 off: float | None = None, off_means: str = "off") -> float | int:
    """A numeric node parameter (``~name``) as a finite ``kind`` inside the bounds.

    Accepts numbers and numeric strings (a launch argument); refuses booleans, text, NaN,
    infinities and values outside the bounds with a ValueError that names the parameter and
    the allowed range. ``off`` is a documented value accepted outside the bounds.
    """
    what = "an integer" if kind is int else "a number"
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{name} must be {what}{_range_text(gt, ge, le, lt)}, got {value!r}")
    try:
        number_value = float(value.strip()) if isinstance(value, str) else float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {what}{_range_text(gt, ge, le, lt)}, got {value!r}") from None
    if off is not None and number_value == off:
        return kind(number_value)
    hint = f" ({off:g} means {off_means})" if off is not None else ""
    if not math.isfinite(number_value):
        raise ValueError(f"{name} must be finite{_range_text(gt, ge, le, lt)}{hint}, got {value!r}")
    if kind is int and number_value != int(number_value):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    problem = out_of_range(number_value, gt=gt, ge=ge, le=le, lt=lt)
    if problem:
        raise ValueError(f"{name} {problem}{hint}, got {value!r}")
    return kind(number_value)


def _range_text(gt: float | None, ge: float | None, le: float | None, lt: float | None) -> str:
    parts = [f"{op} {v:g}" for op, v in ((">", gt), (">=", ge), ("<=", le), ("<", lt)) if v is not None]
    return f" ({', '.join(parts)})" if parts else ""


# ----------------------------------------------------------------------------- --set KEY=VALUE


class ConfigError(ValueError):
    """A configuration value (a ``--set`` override, a config file entry) that is refused; the
    message is one line that names the key and what is allowed."""


class Override(tuple):
    """One ``--set KEY=VALUE``: a ``(key, value)`` pair (``dict()`` takes a list of them) that
    remembers the text it was given as, for the error that refuses it."""

    text: str

    def __new__(cls, key: str, value: Any, text: str | None = None) -> Override:
        self = super().__new__(cls, (key, value))
        self.text = text if text is not None else f"{key}={value}"
        return self


def override(text: str) -> Override:
    """An argparse type for ``--set KEY=VALUE`` (repeatable): the value is YAML (numbers,
    lists, null, true/false), else the text itself; an empty value is null."""
    import yaml

    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r} (no key)")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = value
    return Override(key, parsed, f"{key}={value}")


def check_config(build: Callable[[dict[str, Any]], Any], overrides: Iterable[Any] | Mapping[str, Any] | None,
                 *, model: Any = None, section: str | None = None, source: str = "config",
                 flag: str = "--set") -> Any:
    """``build(overrides)`` (a config loader taking dotted overrides), with every refusal as a
    :class:`ConfigError` of one line.

    A value pydantic refuses is blamed on the override that set it: ``--set
    radar.fading_sigma_db=abc: not a number (allowed: a finite number >= 0)``; one that no
    override touched is the config file's (``source``). An unknown key (``KeyError``) names
    the override too. ``model`` (the pydantic class ``build`` makes) lets the message say
    what the field allows; ``section`` is the prefix overrides may carry (``registration``).
    """
    items = list(overrides.items()) if isinstance(overrides, Mapping) else list(overrides or [])
    try:
        return build(dict(items))
    except KeyError as exc:
        msg = one_line(exc.args[0] if exc.args else exc)
        culprit = next((o for o in items if f"'{o[0]}'" in msg or f"'{section}.{o[0]}'" in msg), None)
        if culprit is not None:
            raise ConfigError(f"{flag} {_override_text(culprit)}: unknown key ({msg})") from None
        raise ConfigError(msg) from None
    except ValueError as exc:
        if not hasattr(exc, "errors"):  # a loader's own one-line refusal
            raise ConfigError(one_line(exc)) from None
        raise ConfigError(validation_message(exc, items, model=model, section=section, source=source,
                                             flag=flag)) from None


def _override_text(item: Any) -> str:
    return getattr(item, "text", None) or f"{item[0]}={item[1]}"


def validation_message(exc: Any, overrides: Iterable[Any] = (), *, model: Any = None, section: str | None = None,
                       source: str = "config", flag: str = "--set") -> str:
    """A pydantic ``ValidationError`` as one line: the first refused value, blamed on the
    override that set it (see :func:`check_config`), with the field's allowed values."""
    items = list(overrides)
    errors = exc.errors()
    parts = []
    for err in errors[:3]:
        loc = tuple(err.get("loc", ()))
        path = _dotted(loc)
        reason = error_reason(err)
        allowed = field_allowed(model, loc) if model is not None else ""
        # a bound or a validator's message says the range itself; a type error does not
        tail = f" (allowed: {allowed})" if allowed and reason in _TYPE_REASONS else ""
        culprit = _culprit(items, path, section)
        if culprit is not None:
            parts.append(f"{flag} {_override_text(culprit)}: {reason}{tail}")
        else:
            where = f"{section}.{path}" if section and path else (path or section or "value")
            parts.append(f"{source}: {where} = {err.get('input')!r}: {reason}{tail}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return one_line("; ".join(parts) + more)


def _dotted(loc: tuple) -> str:
    """A pydantic error location as the dotted key an override uses (list indexes dropped)."""
    keys = []
    for part in loc:
        if isinstance(part, int):
            break
        keys.append(str(part))
    return ".".join(keys)


def _culprit(items: list[Any], path: str, section: str | None) -> Any:
    def norm(key: str) -> str:
        return key[len(section) + 1:] if section and key.startswith(section + ".") else key

    for item in reversed(items):  # the last override of a key is the one that counts
        key = norm(str(item[0]))
        if key == path or path.startswith(key + "."):
            return item
    under = [item for item in items if not path or norm(str(item[0])).startswith(path + ".")]
    return under[-1] if len(under) == 1 else None


_TYPE_REASONS = ("not a number", "not an integer", "not true or false", "must be finite")


def error_reason(err: Mapping[str, Any]) -> str:
    """Why pydantic refused a value, in the words of the door checks (``must be >= 0``)."""
    kind = str(err.get("type", ""))
    ctx = err.get("ctx") or {}
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}
    if kind in bounds:
        bound = next(iter(ctx.values())) if ctx else "?"
        return f"must be {bounds[kind]} {_g(bound)}"
    if kind == "finite_number":
        return "must be finite"
    if kind in ("float_parsing", "float_type"):
        return "not a number"
    if kind in ("int_parsing", "int_type", "int_from_float"):
        return "not an integer"
    if kind in ("bool_parsing", "bool_type"):
        return "not true or false"
    if kind == "literal_error":
        return f"must be {ctx.get('expected', 'one of the listed values')}"
    if kind == "extra_forbidden":
        return "unknown key"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return "a section of settings, not a value (set its keys, KEY.NAME=VALUE)"
    if kind == "missing":
        return "missing"
    if kind in ("too_short", "too_long"):
        return one_line(err.get("msg", kind)).replace("Value ", "").lower()
    msg = one_line(err.get("msg", kind))
    return msg[len("Value error, "):] if msg.startswith("Value error, ") else msg


def _g(value: Any) -> str:
    return f"{value:g}" if isinstance(value, int | float) and not isinstance(value, bool) else str(value)


def field_allowed(model: Any, loc: tuple) -> str:
    """What the field at ``loc`` of the pydantic model class ``model`` accepts ("a finite
    number >= 0", "one of 'fixed', 'motion'"), or "" when it cannot say."""
    info, cls = None, model
    for part in loc:
        if isinstance(part, int):
            break
        fields = getattr(cls, "model_fields", None)
        if not fields or part not in fields:
            return ""
        info = fields[part]
        cls = _inner_model(info.annotation)
    if info is None:
        return ""
    return _describe(info.annotation, info.metadata)


def _inner_model(annotation: Any) -> Any:
    for t in (annotation, *typing.get_args(annotation)):
        if isinstance(t, type) and hasattr(t, "model_fields"):
            return t
    return None


def _describe(annotation: Any, metadata: list[Any]) -> str:
    args = typing.get_args(annotation)
    nullable = typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(None) in args
    base = next((a for a in args if a is not type(None)), annotation) if nullable else annotation
    bounds = []
    for m in metadata:
        for attr, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            v = getattr(m, attr, None)
            if v is not None:
                bounds.append(f"{op} {_g(v)}")
    rng = (" " + ", ".join(bounds)) if bounds else ""
    origin = typing.get_origin(base)
    if base is bool:
        text = "true or false"
    elif base is int:
        text = "an integer" + rng
    elif base is float:
        text = "a finite number" + rng
    elif base is str:
        text = "text"
    elif origin is typing.Literal:
        text = "one of " + ", ".join(repr(a) for a in typing.get_args(base))
    elif origin in (list, tuple):
        inner = [a for a in typing.get_args(base) if a is not Ellipsis]
        n = len(inner) if origin is tuple and Ellipsis not in typing.get_args(base) else None
        first = inner[0] if inner else None
        what = "finite numbers" if first is float else "integers" if first is int else "values"
        text = f"a list of {n} {what}" if n else f"a list of {what}"
    else:
        return ""
    return text + (", or null" if nullable else "")
