"""Typed configs: nested dataclasses, validated on every field, merged recursively.

Every setting a run records is a field of a config dataclass (sim, reward, env, policy, PPO,
distillation, training). A field is declared with its type and, where it has one, its allowed
range and a line of documentation::

    @dataclass
    class PPOConfig(Config):
        actor_lr: float = param(2e-5, "actor learning rate", gt=0)

Construction (in code, from a checkpoint's JSON, or from ``--set a.b=value`` on the command
line) converts each value to its field's type or refuses it with one :class:`UserError` line
that names the field, its type and its allowed range. Nested sections merge field by field,
so two overrides of one section both survive. ``to_dict`` / ``from_dict`` round-trip a
resolved config through JSON (run folders' ``config.json``, checkpoints).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import math
import operator
import sys
import types
import typing
from dataclasses import MISSING, fields, is_dataclass

from polymimic.errors import UserError

_NONE_WORDS = ("none", "null")
MAX_LIST_ITEMS = 4096  # a config list (clips, hidden sizes); more is a mistake, not a setting
_TRUE_WORDS = ("true", "yes", "on", "1")
_FALSE_WORDS = ("false", "no", "off", "0")


def param(
    default=MISSING,
    doc: str = "",
    *,
    factory=MISSING,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple | None = None,
):
    """A config field with documentation and an allowed range (``gt``/``ge``/``lt``/``le`` for
    numbers, ``choices`` for anything)."""
    meta = {"doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices}
    if factory is not MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class Config:
    """Base of every config dataclass: values are converted and checked at construction.

    Subclasses may define ``check(self)`` for rules that involve several fields.
    """

    def __post_init__(self):
        where = type(self).__name__
        hints = _hints(type(self))
        for f in fields(self):
            value = _coerce(getattr(self, f.name), hints[f.name], f"{where}.{f.name}")
            _check_range(value, f, hints[f.name], f"{where}.{f.name}")
            object.__setattr__(self, f.name, value)  # also for frozen dataclasses
        check = getattr(self, "check", None)
        if check is not None:
            check()


def to_dict(cfg) -> dict:
    """A config as JSON-ready nested dicts (tuples become lists)."""

    def plain(v):
        if is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def from_dict(cls, data: dict, where: str | None = None):
    """``cls`` with the fields of ``data`` (a possibly partial nested dict) over its defaults."""
    return merge(cls(), data, where or cls.__name__)


def merge(cfg, overrides: dict, where: str = ""):
    """A copy of ``cfg`` with ``overrides`` (nested dicts) applied field by field. ``where``
    (the path of ``cfg`` in its parent, for messages) defaults to the class name."""
    where = where or type(cfg).__name__
    if not isinstance(overrides, dict):
        raise UserError(f"{where}: expected a mapping of fields, got {type(overrides).__name__}")
    hints = _hints(type(cfg))
    by_name = {f.name: f for f in fields(cfg)}
    names = set(by_name)
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise UserError(
                f"{where}: unknown field '{key}' of {type(cfg).__name__} "
                f"(known: {', '.join(sorted(names))})"
            )
        current = getattr(cfg, key)
        if is_dataclass(current) and isinstance(value, dict):
            changes[key] = merge(current, value, f"{where}.{key}")
        else:  # checked here too, so that a refusal names the field's whole path
            changes[key] = _coerce(value, hints[key], f"{where}.{key}")
            _check_range(changes[key], by_name[key], hints[key], f"{where}.{key}")
    return dataclasses.replace(cfg, **changes)


def parse_override(text: str) -> tuple[list[str], str]:
    """``'ppo.actor_lr=3e-4'`` -> ``(['ppo', 'actor_lr'], '3e-4')``."""
    key, sep, raw = text.partition("=")
    path = [p.strip() for p in key.strip().split(".")]
    if not sep or not all(path):
        raise UserError(f"--set {text}: expected FIELD=VALUE, e.g. ppo.actor_lr=3e-4")
    return path, raw.strip()


def apply_overrides(cfg, overrides: list[str] | None, where: str = "--set"):
    """``cfg`` with each ``FIELD=VALUE`` of ``overrides`` applied in order; each value is read
    as its field's type (``clips=walk,crawl``, ``policy.actor_hidden=512,256``,
    ``ppo.desired_kl=none``, ``stop_on_success=false``)."""
    for text in overrides or []:
        path, raw = parse_override(text)
        nested: dict = {}
        cur = nested
        for p in path[:-1]:
            cur = cur.setdefault(p, {})
        cur[path[-1]] = _Raw(raw)
        try:
            cfg = merge(cfg, nested)
        except UserError as e:
            raise UserError(f"{where} {_short(text)}: {e}") from None
    return cfg


def describe(cfg, prefix: str = "") -> list[dict]:
    """Every leaf field of a config (instance or class): path, type, value, range and doc."""
    cfg = cfg() if isinstance(cfg, type) else cfg
    hints = _hints(type(cfg))
    rows = []
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value):
            rows += describe(value, f"{prefix}{f.name}.")
            continue
        rows.append(
            {
                "field": prefix + f.name,
                "type": _type_name(hints[f.name]),
                "value": value,
                "range": _range_text(f),
                "doc": f.metadata.get("doc", ""),
            }
        )
    return rows


# ---------------------------------------------------------------- conversion and checks


class _Raw(str):
    """A value as typed on the command line: converted by its field's type, not guessed."""


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _coerce(value, hint, where: str):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, _Raw) and value.lower() in _NONE_WORDS):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(value, inner[0], where)
        raise TypeError(f"{where}: unsupported config type {hint}")
    if isinstance(hint, type) and is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, dict):
            return merge(hint(), value, where)
        raise UserError(
            f"{where} is a section ({hint.__name__}), not a value: set its fields, "
            f"e.g. {where.split('.', 1)[-1]}.{fields(hint)[0].name}=..."
        )
    if origin is tuple:
        return _coerce_tuple(value, args, where)
    if origin is dict or hint is dict:
        if isinstance(value, _Raw):
            value = _literal(value, where, "a mapping like {'walk': 'walk.pt'}")
        if not isinstance(value, dict):
            raise _type_error(where, hint, value)
        if args:
            key_t, val_t = args
            return {_coerce(k, key_t, where): _coerce(v, val_t, where) for k, v in value.items()}
        return dict(value)
    if hint is bool:
        if isinstance(value, _Raw):
            low = value.lower()
            if low in _TRUE_WORDS or low in _FALSE_WORDS:
                return low in _TRUE_WORDS
        if isinstance(value, bool):
            return value
        raise _type_error(where, hint, value)
    if hint is int:
        if isinstance(value, _Raw):
            value = _number(value, where, hint)
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _type_error(where, hint, value)
    if hint is float:
        if isinstance(value, _Raw):
            value = _number(value, where, hint)
        if isinstance(value, int | float) and not isinstance(value, bool):
            beyond = isinstance(value, int) and abs(value) > sys.float_info.max
            if beyond or not math.isfinite(value):
                raise UserError(f"{where}: expected a number, got {str(value)[:24]} (finite only)")
            return float(value)
        raise _type_error(where, hint, value)
    if hint is str:
        if isinstance(value, str):
            return str(value)
        raise _type_error(where, hint, value)
    raise TypeError(f"{where}: unsupported config type {hint}")


def _coerce_tuple(value, args, where: str) -> tuple:
    item = args[0] if args else str
    if isinstance(value, _Raw):
        text = value.strip()
        if text == "":
            value = ()
        elif text[0] in "([":
            value = _literal(text, where, "a list like 512,256")
        else:
            value = [_Raw(x.strip()) for x in text.split(",")]
    if isinstance(value, str) or not isinstance(value, list | tuple):
        raise _type_error(where, tuple[item, ...], value)
    if len(value) > MAX_LIST_ITEMS:
        raise UserError(f"{where}: a list of {len(value)} items (at most {MAX_LIST_ITEMS})")
    return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))


def _literal(text: str, where: str, example: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise UserError(f"{where}: cannot read '{text}' (expected {example})") from None


def _number(text: str, where: str, hint):
    if not text.isascii():  # float() also reads other scripts' digits, e.g. '５' as 5
        raise UserError(f"{where}: expected {_type_name(hint)}, got '{text}'")
    try:
        return int(text) if hint is int and text.lstrip("+-").isdigit() else float(text)
    except ValueError:
        raise UserError(f"{where}: expected {_type_name(hint)}, got '{text}'") from None


def _short(text: str, limit: int = 60) -> str:
    """``text`` cut to ``limit`` characters for a one-line message."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _type_error(where: str, hint, value) -> UserError:
    got = (
        f"'{_short(value)}'"
        if isinstance(value, str)
        else f"{_short(repr(value))} ({type(value).__name__})"
    )
    return UserError(f"{where}: expected {_type_name(hint)}, got {got}")


def _check_range(value, f, hint, where: str) -> None:
    m = f.metadata
    if value is None:
        return
    choices = m.get("choices")
    if choices is not None and value not in choices:
        raise UserError(
            f"{where}: {_short(repr(value))} is not allowed ({_type_name(hint)}, one of "
            f"{', '.join(map(repr, choices))})"
        )
    # operator's comparisons are exact for ints beyond float range too
    tests = {"gt": operator.gt, "ge": operator.ge, "lt": operator.lt, "le": operator.le}
    bounds = [(tests[k], m[k]) for k in tests if m.get(k) is not None]
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not all(test(v, b) for test, b in bounds):
            allowed = f"{_type_name(hint)} {_range_text(f)}"
            raise UserError(f"{where}: {_short(repr(value))} is out of range ({allowed})")


def _range_text(f) -> str:
    """``in [0, 1]``, ``in (0, 0.05]``, ``>= 1``, ``one of 'a', 'b'`` or ''."""
    m = f.metadata
    low = ("[", m["ge"]) if m.get("ge") is not None else ("(", m.get("gt"))
    high = ("]", m["le"]) if m.get("le") is not None else (")", m.get("lt"))
    parts = []
    if low[1] is not None and high[1] is not None:
        parts.append(f"in {low[0]}{_bound(low[1])}, {_bound(high[1])}{high[0]}")
    elif low[1] is not None:
        parts.append(f"{'>=' if low[0] == '[' else '>'} {_bound(low[1])}")
    elif high[1] is not None:
        parts.append(f"{'<=' if high[0] == ']' else '<'} {_bound(high[1])}")
    if m.get("choices") is not None:
        parts.append("one of " + ", ".join(map(repr, m["choices"])))
    return ", ".join(parts)


def _bound(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _type_name(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else _type_name(a) for a in args)
    if origin is tuple:
        return f"list of {_type_name(args[0]) if args else 'str'}"
    if origin is dict:
        return f"mapping {_type_name(args[0])} -> {_type_name(args[1])}" if args else "mapping"
    return getattr(hint, "__name__", str(hint))
