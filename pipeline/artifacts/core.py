"""The machinery of the files layer: one error type, strict typed records, JSON and Parquet IO.

A record is a frozen dataclass whose fields declare how they are read from and written to JSON
(:func:`key`). ``Record.from_dict(data, where)`` reads strictly (a missing field, a value of the
wrong type or an unknown key is an :class:`ArtifactError` naming the file and the dotted field);
``record.to_dict()`` gives back exactly the JSON the stages wrote (same keys in the same order, same
nesting, the same values: numbers are never coerced, so ``0`` stays ``0`` and ``0.0`` stays ``0.0``).

Summaries carry a ``schema_version``: the writers add it, the readers check it (missing means 1, a
newer version than this code knows is an error) and ``to_dict()`` leaves it out, so that the dict
form of a record is the stage's own JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from pipeline.artifacts.stage_output import atomic_write_text
from pipeline.metrics import Estimate

if TYPE_CHECKING:
    import pandas as pd

SCHEMA_VERSION_KEY = "schema_version"


class ArtifactError(ValueError):
    """A stage output cannot be read or written: missing, truncated, malformed, or from a newer
    version. The message names the file and the field: ``runs/x/eval/summary.json: targets.pybullet.gap: missing``."""


@dataclasses.dataclass(frozen=True)
class At:
    """Where a value is being read, for error messages."""

    file: str
    """The file, as the caller named it."""
    field: str = ""
    """The dotted path of the value inside the file ('' for the whole file)."""

    def child(self, key: str) -> At:
        return At(self.file, f"{self.field}.{key}" if self.field else str(key))

    def item(self, index: int) -> At:
        return At(self.file, f"{self.field}[{index}]")

    def error(self, problem: str) -> ArtifactError:
        return ArtifactError(f"{self.file}: {self.field}: {problem}" if self.field else f"{self.file}: {problem}")


def where_at(where: At | str | os.PathLike) -> At:
    """``where`` as an :class:`At`: a file name (or path) becomes the whole file."""
    return where if isinstance(where, At) else At(str(where))


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:40] + "...")
    return repr(value) if isinstance(value, (int, float)) else type(value).__name__


# Converters: ``read(value, at)`` checks a JSON value and returns the record's value;
# ``write(value)`` gives the JSON value back.


@dataclasses.dataclass(frozen=True)
class Scalar:
    """A JSON string, number or boolean, kept exactly as read (ints stay ints)."""

    kinds: tuple[type, ...]
    name: str

    def read(self, value, at: At):
        # bool is an int to Python, not to JSON: true is no count and 1 is no flag
        if not isinstance(value, self.kinds) or (isinstance(value, bool) and bool not in self.kinds):
            raise at.error(f"expected {self.name}, got {_describe(value)}")
        return value

    def write(self, value):
        return value


STR = Scalar((str,), "a string")
INT = Scalar((int,), "an integer")
NUMBER = Scalar((int, float), "a number")
BOOL = Scalar((bool,), "true or false")
STR_OR_NUMBER = Scalar((str, int, float), "a string or a number")


@dataclasses.dataclass(frozen=True)
class Choice:
    """One of a few strings."""

    values: tuple[str, ...]

    def read(self, value, at: At) -> str:
        STR.read(value, at)
        if value not in self.values:
            raise at.error(f"expected one of {', '.join(self.values)}, got {value!r}")
        return value

    def write(self, value) -> str:
        return value


@dataclasses.dataclass(frozen=True)
class Nullable:
    """``null`` or the inner converter's value."""

    inner: Any

    def read(self, value, at: At):
        return None if value is None else self.inner.read(value, at)

    def write(self, value):
        return None if value is None else self.inner.write(value)


@dataclasses.dataclass(frozen=True)
class ListOf:
    """A JSON list, read as a tuple."""

    inner: Any

    def read(self, value, at: At) -> tuple:
        if not isinstance(value, list):
            raise at.error(f"expected a list, got {_describe(value)}")
        return tuple(self.inner.read(v, at.item(i)) for i, v in enumerate(value))

    def write(self, value) -> list:
        return [self.inner.write(v) for v in value]


@dataclasses.dataclass(frozen=True)
class MappingOf:
    """A JSON object with free keys (target names, parameters, ...), read in file order."""

    inner: Any

    def read(self, value, at: At) -> dict:
        if not isinstance(value, dict):
            raise at.error(f"expected an object, got {_describe(value)}")
        return {k: self.inner.read(v, at.child(k)) for k, v in value.items()}

    def write(self, value) -> dict:
        return {k: self.inner.write(v) for k, v in value.items()}


@dataclasses.dataclass(frozen=True)
class Nested:
    """A JSON object read as a record."""

    record: type

    def read(self, value, at: At):
        return self.record.from_dict(value, at)

    def write(self, value) -> dict:
        return value.to_dict()


class EstimateConv:
    """``{"value", "ci_low", "ci_high"}``: a statistic with its confidence interval, read as
    :class:`pipeline.metrics.Estimate` (the type the analysis returns)."""

    def read(self, value, at: At) -> Estimate:
        if not isinstance(value, dict):
            raise at.error(f"expected an object, got {_describe(value)}")
        for name in value:
            if name not in ("value", "ci_low", "ci_high"):
                raise at.child(name).error("unknown key")
        parts = []
        for name in ("value", "ci_low", "ci_high"):
            if name not in value:
                raise at.child(name).error("missing")
            parts.append(NUMBER.read(value[name], at.child(name)))
        return Estimate(*parts)

    def write(self, value: Estimate) -> dict:
        return value.as_dict()


ESTIMATE = EstimateConv()


class AnyObject:
    """A JSON object kept verbatim (a resolved config, a manifest)."""

    def read(self, value, at: At) -> dict:
        if not isinstance(value, dict):
            raise at.error(f"expected an object, got {_describe(value)}")
        return value

    def write(self, value) -> dict:
        return value


OBJECT = AnyObject()


def key(conv, name: str | None = None, optional: bool = False):
    """A record field read with ``conv`` from JSON key ``name`` (default: the field's name).

    ``optional``: the key may be absent (outputs of older versions); the field is then None and
    ``to_dict()`` leaves the key out again."""
    metadata = {"conv": conv, "key": name, "optional": optional}
    return dataclasses.field(default=None, metadata=metadata) if optional else dataclasses.field(metadata=metadata)


def _json_key(f: dataclasses.Field) -> str:
    return f.metadata["key"] or f.name


def check_schema_version(value, at: At, known: int) -> int:
    """The version of a versioned file: an integer from 1 to ``known`` (the newest this code reads)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise at.error(f"expected a positive integer, got {_describe(value)}")
    if value > known:
        raise at.error(f"version {value} is newer than this pipeline reads (up to {known}); update the pipeline")
    return value


class Record:
    """A typed record of a file (or of part of one). Subclasses are frozen, keyword-only
    dataclasses with ``eq=False``: two records are equal when they would be written identically
    (NaN equals NaN, 0 differs from 0.0)."""

    SCHEMA_VERSION: ClassVar[int | None] = None
    """Versioned records (summaries, baselines) are written with this ``schema_version``."""

    @classmethod
    def from_dict(cls, data, where: At | str | os.PathLike = "<dict>"):
        """The record of ``data`` (the file's JSON), read strictly; errors name ``where``."""
        at = where_at(where)
        if not isinstance(data, dict):
            raise at.error(f"expected an object, got {_describe(data)}")
        data = dict(data)
        if cls.SCHEMA_VERSION is not None:
            check_schema_version(data.pop(SCHEMA_VERSION_KEY, 1), at.child(SCHEMA_VERSION_KEY), cls.SCHEMA_VERSION)
        fields = dataclasses.fields(cls)
        known = {_json_key(f) for f in fields}
        for name in data:
            if name not in known:
                raise at.child(name).error("unknown key")
        values = {}
        for f in fields:
            name = _json_key(f)
            if name in data:
                values[f.name] = f.metadata["conv"].read(data[name], at.child(name))
            elif not f.metadata["optional"]:
                raise at.child(name).error("missing")
        return cls(**values)

    def to_dict(self) -> dict:
        """The JSON form, exactly as the stage writes it (without ``schema_version``)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None and f.metadata["optional"]:
                continue
            out[_json_key(f)] = f.metadata["conv"].write(value)
        return out

    def to_file_dict(self) -> dict:
        """What the file holds: :meth:`to_dict` with ``schema_version`` first on a versioned record."""
        data = self.to_dict()
        return data if self.SCHEMA_VERSION is None else {SCHEMA_VERSION_KEY: self.SCHEMA_VERSION, **data}

    def __eq__(self, other) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        return _canonical(self.to_dict()) == _canonical(other.to_dict())

    __hash__ = None


def _canonical(data) -> str:
    return json.dumps(data, default=str)


def record(cls):
    """Decorator: a frozen, keyword-only record dataclass (field order = JSON key order)."""
    return dataclasses.dataclass(frozen=True, kw_only=True, eq=False)(cls)


# Files.


def read_json(path: Path, required: bool = True):
    """The JSON value of ``path``; None when it is absent and not ``required``."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        if required:
            raise ArtifactError(f"{path}: missing") from None
        return None
    except UnicodeDecodeError as exc:
        raise ArtifactError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise ArtifactError(f"{path}: unreadable ({exc.strerror or exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ArtifactError(f"{path}: not valid JSON ({exc})") from None


def read_object(path: Path, required: bool = True) -> dict | None:
    """A JSON file holding one object (a manifest), verbatim."""
    data = read_json(path, required)
    return None if data is None else OBJECT.read(data, At(str(path)))


def read_record(cls: type, path: Path, required: bool = True):
    """The record ``cls`` of a JSON file; None when it is absent and not ``required``."""
    data = read_json(path, required)
    return None if data is None else cls.from_dict(data, At(str(path)))


def write_record(path: Path, rec: Record, indent: int = 2, default=None, newline: bool = False) -> None:
    """Write a record's JSON atomically, its ``schema_version`` first when it has one."""
    text = json.dumps(rec.to_file_dict(), indent=indent, default=default)
    atomic_write_text(Path(path), text + ("\n" if newline else ""))


def _missing_columns(table: pd.DataFrame, columns: Sequence[str]) -> list[str]:
    return [c for c in columns if c not in table.columns]


def read_table(path: Path, columns: Sequence[str], required: bool = True) -> pd.DataFrame | None:
    """A Parquet table that has at least ``columns``; None when it is absent and not ``required``."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        if required:
            raise ArtifactError(f"{path}: missing")
        return None
    try:
        table = pd.read_parquet(path)
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: unreadable Parquet ({str(exc).splitlines()[0]})") from None
    missing = _missing_columns(table, columns)
    if missing:
        raise ArtifactError(f"{path}: column {', '.join(missing)}: missing")
    return table


def write_table(path: Path, table: pd.DataFrame, columns: Sequence[str]) -> None:
    """Write a Parquet table through a temporary sibling renamed at the end."""
    path = Path(path)
    missing = _missing_columns(table, columns)
    if missing:
        raise ArtifactError(f"{path}: column {', '.join(missing)}: missing from the table to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    table.to_parquet(tmp)
    tmp.replace(path)
