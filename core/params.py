"""The one reader of params.yaml: each section is checked against its schema (pipeline.params.<section>)
before a stage works with it. Unknown keys, missing keys, wrong types and out-of-range values stop
the stage with a `ParamsError` that names the key, quotes the value and says what was expected."""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from core.errors import InputError, quote
from core.files import PARAMS_FILE


class ParamsError(InputError):
    """A bad value in params.yaml: `key` is its dotted path (e.g. train.optimizer.lr)."""

    def __init__(self, key: str, reason: str, file: str | os.PathLike = PARAMS_FILE):
        self.key = key
        super().__init__(file, key, reason)


def _kind(value: Any) -> str:
    return {
        type(None): "null",
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a text",
        list: "a list",
        dict: "a mapping",
    }.get(type(value), type(value).__name__)


class Spec:
    """What one value must be. `check` returns the value as the stages use it (an int given for a
    float becomes a float) or raises ParamsError naming `key`."""

    expected = "a value"

    def check(self, value: Any, key: str) -> Any:
        raise NotImplementedError

    def fail(self, value: Any, key: str, expected: str | None = None) -> ParamsError:
        if value is None or isinstance(value, bool):
            shown = {None: "null", True: "true", False: "false"}[value]
        else:
            text = str(value) if not isinstance(value, str) and len(str(value)) <= 60 else quote(value, 60)
            shown = f"{text} ({_kind(value)})"
        return ParamsError(key, f"{shown}: expected {expected or self.expected}")


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return " and ".join(parts)


@dataclass(frozen=True)
class Int(Spec):
    """An integer (not a boolean, not a float such as 2.5 or 2.0) within [lo, hi]."""

    lo: int | None = None
    hi: int | None = None

    @property
    def expected(self) -> str:  # type: ignore[override]
        r = _range_text(self.lo, self.hi, False, False)
        return f"an integer {r}".strip()

    def check(self, value: Any, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(value, key)
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise self.fail(value, key)
        return value


@dataclass(frozen=True)
class Float(Spec):
    """A finite number within its bounds; an integer is taken as a float."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    @property
    def expected(self) -> str:  # type: ignore[override]
        r = _range_text(self.lo, self.hi, self.lo_open, self.hi_open)
        return f"a number {r}".strip()

    def check(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(value, key)
        v = float(value)
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            raise self.fail(value, key)
        if self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)):
            raise self.fail(value, key)
        return v


@dataclass(frozen=True)
class Bool(Spec):
    expected = "true or false"

    def check(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(value, key)
        return value


@dataclass(frozen=True)
class Choice(Spec):
    """One of the given texts."""

    options: tuple[str, ...]

    @property
    def expected(self) -> str:  # type: ignore[override]
        return "one of " + ", ".join(self.options)

    def check(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or value not in self.options:
            raise self.fail(value, key)
        return value


@dataclass(frozen=True)
class Text(Spec):
    """A non-empty text (a path, a device name)."""

    expected = "a non-empty text"

    def check(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(value, key)
        return value


@dataclass(frozen=True)
class Nullable(Spec):
    """null, or a value of `inner`."""

    inner: Spec

    @property
    def expected(self) -> str:  # type: ignore[override]
        return f"null or {self.inner.expected}"

    def check(self, value: Any, key: str) -> Any:
        if value is None:
            return None
        try:
            return self.inner.check(value, key)
        except ParamsError as e:
            if e.key != key:
                raise
            raise self.fail(value, key) from None


@dataclass(frozen=True)
class Seq(Spec):
    """A list of `item`s: exactly `length` long, or between min_len and max_len; `ordered` for a
    [low, high] range; `unique` for ids."""

    item: Spec
    length: int | None = None
    min_len: int = 0
    max_len: int | None = None
    ordered: bool = False
    unique: bool = False

    @property
    def expected(self) -> str:  # type: ignore[override]
        if self.ordered:
            return f"[low, high] with low <= high, each {self.item.expected}"
        n = (
            f"{self.length}"
            if self.length is not None
            else f"at least {self.min_len}"
            if self.max_len is None
            else f"{self.min_len} to {self.max_len}"
        )
        return f"a list of {n} values, each {self.item.expected}" + (", no duplicates" if self.unique else "")

    def check(self, value: Any, key: str) -> list[Any]:
        if not isinstance(value, list):
            raise self.fail(value, key)
        n = len(value)
        if (
            (self.length is not None and n != self.length)
            or n < self.min_len
            or (self.max_len is not None and n > self.max_len)
        ):
            raise self.fail(value, key)
        out = [self.item.check(v, f"{key}[{i}]") for i, v in enumerate(value)]
        if self.ordered and out[0] > out[1]:
            raise self.fail(value, key)
        if self.unique and len(set(map(str, out))) != len(out):
            raise self.fail(value, key)
        return out


@dataclass(frozen=True)
class Section(Spec):
    """A mapping with exactly these keys (none unknown, none missing)."""

    keys: Mapping[str, Spec]
    expected = "a mapping"

    def check(self, value: Any, key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(value, key)
        prefix = f"{key}." if key else ""
        for name in value:
            if name not in self.keys:
                raise ParamsError(f"{prefix}{name}", unknown_key_reason(str(name), list(self.keys)))
        missing = [name for name in self.keys if name not in value]
        if missing:
            raise ParamsError(
                f"{prefix}{missing[0]}",
                "missing key (every key has its value in params.yaml; there are no defaults elsewhere)",
            )
        return {name: spec.check(value[name], f"{prefix}{name}") for name, spec in self.keys.items()}


@dataclass(frozen=True)
class Table(Spec):
    """A mapping of free names (checked by `name`) to values of `value`, at least one entry."""

    value: Spec
    name: Callable[[str], str | None] = field(default=lambda n: None)  # returns a reason when bad
    expected = "a mapping of names to values"

    def check(self, value: Any, key: str) -> dict[str, Any]:
        if not isinstance(value, dict) or not value:
            raise self.fail(value, key, "a non-empty mapping")
        out = {}
        for name, v in value.items():
            why = self.name(str(name))
            if why:
                raise ParamsError(f"{key}.{name}", why)
            out[str(name)] = self.value.check(v, f"{key}.{name}")
        return out


@dataclass(frozen=True)
class Either(Spec):
    """The first of `options` that takes the value."""

    options: tuple[Spec, ...]

    @property
    def expected(self) -> str:  # type: ignore[override]
        return " or ".join(o.expected for o in self.options)

    def check(self, value: Any, key: str) -> Any:
        for option in self.options:
            try:
                return option.check(value, key)
            except ParamsError as e:
                if e.key != key:  # the value had the option's shape but a bad part: say that
                    raise
        raise self.fail(value, key)


def unknown_key_reason(name: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    return f"unknown key; {hint}expected one of " + ", ".join(known)


class _Yaml12Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: `1e-05` is a number, as DVC (ruamel.yaml)
    reads and writes it (`dvc exp run -S train.optimizer.lr=1e-05`); YAML 1.1 would make it a text."""


_Yaml12Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def read_yaml(path: str | os.PathLike = PARAMS_FILE) -> dict[str, Any]:
    """params.yaml as it is written (a mapping), unchecked."""
    path = Path(path)
    try:
        with open(path) as f:
            doc = yaml.load(f, Loader=_Yaml12Loader)
    except OSError as e:
        raise InputError(path, "file", f"cannot read: {e.strerror}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "file"
        raise InputError(path, where, f"not valid YAML: {getattr(e, 'problem', e)}") from None
    if not isinstance(doc, dict):
        raise InputError(path, "top level", "params file is not a mapping")
    return doc


def check_params(
    doc: Mapping[str, Any], sections: Mapping[str, Spec], top: Mapping[str, Spec], file: str | os.PathLike = PARAMS_FILE
) -> dict[str, Any]:
    """The checked `top` keys and `sections` of a params mapping (other sections are left out and
    not looked at). Raises ParamsError naming the first bad key."""
    out: dict[str, Any] = {}
    try:
        for name, spec in {**top, **sections}.items():
            if name not in doc:
                raise ParamsError(
                    name, "missing key (every key has its value in params.yaml; there are no defaults elsewhere)"
                )
            out[name] = spec.check(doc[name], name)
    except ParamsError as e:
        if str(e.file) != str(file):
            raise ParamsError(e.key, e.reason, file) from None
        raise
    return out


def unknown_top_keys(doc: Mapping[str, Any], known: Sequence[str], file: str | os.PathLike = PARAMS_FILE) -> None:
    """A top-level key that no section schema knows is a typo: raise ParamsError."""
    for name in doc:
        if name not in known:
            raise ParamsError(str(name), unknown_key_reason(str(name), known), file)
