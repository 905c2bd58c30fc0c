"""The declarative schema: field specs, symbolic dimensions and their caps, size limits.

A message kind is declared once, as a frozen dataclass whose fields carry a spec::

    states: np.ndarray = wire(Array(("H+1", 6)), "m, m, rad, m/s, m/s, rad/s", "...")

The same spec checks a value built locally (in ``__post_init__``) and a value decoded
from the wire (``from_wire`` then the same check), and writes it (``to_wire``), so the
sender can never publish what a receiver would refuse. Symbolic dimensions (``H``,
``N``, ``M``, ``Q``) must agree between the fields of one payload and stay within the
caps of :data:`DIMENSIONS`.

Decoding first tries :func:`quick_build`, one pass of ``Spec.quick`` over the fields,
which accepts only plainly valid values (the same ones, with the same results); any
doubt, every error included, falls through to ``from_wire`` and the checks, which word
the refusal.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cfot.protocol.errors import InvalidMessage, KeyFormatError, Reject
from cfot.protocol.keys import MAX_ASVS

SCHEMA_VERSION = 4  # the version this build writes and the only one it accepts (2: AsvCommand.positions; 3: ObjectCommand residuals; 4: the plans in the commands)

MAX_PAYLOAD_BYTES = 1 << 20  # bytes, the largest encoded message accepted (1 MiB)
MAX_ARRAY_ELEMENTS = 1 << 16  # elements in one array
MAX_STRING_LENGTH = 256  # characters in one string field
MAX_INT = (1 << 63) - 1  # the largest integer field (fits msgpack int64)
FLOAT64 = "<f8"  # the array dtype on the wire: little-endian IEEE 754 binary64


@dataclass(frozen=True)
class Dimension:
    """A symbolic array dimension and its bounds (inclusive)."""

    name: str
    minimum: int
    maximum: int
    doc: str


DIMENSIONS: dict[str, Dimension] = {
    d.name: d
    for d in (
        Dimension("H", 1, 64, "prediction horizon, in steps"),
        Dimension("N", 1, MAX_ASVS, "number of ASVs"),
        Dimension("M", 0, 64, "number of towlines"),
        Dimension("Q", 0, 64, "number of moving obstacles"),
        Dimension("S", 0, 256, "ADMM iterations of a step"),
    )
}

_DIM_PATTERN = re.compile(r"([A-Z])(?:\+([0-9]+))?")


def _fail(reason: Reject, path: str, detail: str) -> InvalidMessage:
    return InvalidMessage(reason, f"{path}: {detail}")


def _show(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Dims:
    """The values of the symbolic dimensions seen so far in one payload."""

    def __init__(self) -> None:
        self._values: dict[str, tuple[int, str]] = {}

    def bind(self, name: str, value: int, path: str) -> None:
        """Record ``name = value`` (seen in ``path``), refusing a disagreement or a cap."""
        if name in self._values:
            bound, where = self._values[name]
            if bound != value:
                raise _fail(
                    Reject.SHAPE_MISMATCH, path, f"{name} = {value} here but {bound} in {where}"
                )
            return
        dim = DIMENSIONS[name]
        if value > dim.maximum:
            raise _fail(Reject.TOO_LARGE, path, f"{name} = {value} is over its cap {dim.maximum}")
        if value < dim.minimum:
            raise _fail(
                Reject.SHAPE_MISMATCH, path, f"{name} = {value} is under its minimum {dim.minimum}"
            )
        self._values[name] = (value, path)

    def __getitem__(self, name: str) -> int:
        return self._values[name][0]


class Spec:
    """How one field is typed, checked and written. Subclasses override what differs."""

    def coerce(self, value: Any, path: str) -> Any:
        """Normalise a value (built locally or read from the wire) or raise WRONG_TYPE."""
        return value

    def check(self, value: Any, path: str, dims: Dims) -> None:
        """Check a coerced value's range, shape and finiteness."""

    def from_wire(self, raw: Any, path: str) -> Any:
        """Turn the msgpack form into the Python form (arrays); scalars pass through."""
        return raw

    def to_wire(self, value: Any) -> Any:
        """Turn the Python form into the msgpack form."""
        return value

    def quick(self, raw: Any, path: str, dims: Dims) -> Any:
        """The value of a plainly valid msgpack form, or :data:`NOT_PLAIN`.

        The fast path of decoding: it accepts only what ``from_wire``, ``coerce`` and
        ``check`` accept, with the same value, and leaves anything else (every error
        included) to them, so that the refusal and its message are theirs.
        """
        return NOT_PLAIN

    def describe(self) -> str:
        """A short type description for the documentation."""
        raise NotImplementedError


NOT_PLAIN = object()  # Spec.quick: "take the full path"


@dataclass(frozen=True)
class Int(Spec):
    """An integer in [minimum, maximum]; below zero where minimum >= 0 is NEGATIVE."""

    minimum: int = 0
    maximum: int = MAX_INT

    def coerce(self, value, path):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise _fail(Reject.WRONG_TYPE, path, f"expected an int, got {_show(value)}")
        return int(value)

    def quick(self, raw, path, dims):
        return raw if type(raw) is int and self.minimum <= raw <= self.maximum else NOT_PLAIN

    def check(self, value, path, dims):
        if value < 0 <= self.minimum:
            raise _fail(Reject.NEGATIVE, path, f"{value} is negative")
        if not self.minimum <= value <= self.maximum:
            raise _fail(
                Reject.BAD_VALUE, path, f"{value} is outside [{self.minimum}, {self.maximum}]"
            )

    def describe(self):
        if self.maximum == MAX_INT:
            return f"int >= {self.minimum}"
        return f"int in {self.minimum}..{self.maximum}"


_ANY_INT = Int()


@dataclass(frozen=True)
class Exactly(Spec):
    """An integer that must equal ``value``; any other integer is refused with ``reason``."""

    value: int
    reason: Reject

    def coerce(self, value, path):
        return _ANY_INT.coerce(value, path)

    def quick(self, raw, path, dims):
        return raw if type(raw) is int and raw == self.value else NOT_PLAIN

    def check(self, value, path, dims):
        if value != self.value:
            raise _fail(self.reason, path, f"{value}, this build speaks {self.value}")

    def describe(self):
        return f"int, = {self.value}"


@dataclass(frozen=True)
class IntChoice(Spec):
    """An integer that must be a value of an IntEnum (converted to the member)."""

    choices: type[enum.IntEnum]
    reason: Reject = Reject.BAD_VALUE

    def coerce(self, value, path):
        value = _ANY_INT.coerce(value, path)
        try:
            return self.choices(value)
        except ValueError:
            raise _fail(self.reason, path, f"{value} is not a {self.choices.__name__}") from None

    def to_wire(self, value):
        return int(value)

    def quick(self, raw, path, dims):
        if type(raw) is not int:
            return NOT_PLAIN
        return self.choices._value2member_map_.get(raw, NOT_PLAIN)

    def describe(self):
        return f"int, a {self.choices.__name__}"


@dataclass(frozen=True)
class Float(Spec):
    """A finite float (an int is accepted and converted), optionally >= minimum."""

    minimum: float | None = None

    def coerce(self, value, path):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise _fail(Reject.WRONG_TYPE, path, f"expected a float, got {_show(value)}")
        return float(value)

    def quick(self, raw, path, dims):
        if type(raw) is not float or not math.isfinite(raw):
            return NOT_PLAIN  # ints too: the full path converts them
        return raw if self.minimum is None or raw >= self.minimum else NOT_PLAIN

    def check(self, value, path, dims):
        if not math.isfinite(value):
            raise _fail(Reject.NON_FINITE, path, f"{value} is not finite")
        if self.minimum is not None and value < self.minimum:
            if self.minimum == 0:
                raise _fail(Reject.NEGATIVE, path, f"{value} is negative")
            raise _fail(Reject.BAD_VALUE, path, f"{value} is under {self.minimum}")

    def describe(self):
        return "float" if self.minimum is None else f"float >= {self.minimum:g}"


@dataclass(frozen=True)
class Bool(Spec):
    """A boolean (msgpack true/false, not 0/1)."""

    def coerce(self, value, path):
        if not isinstance(value, (bool, np.bool_)):
            raise _fail(Reject.WRONG_TYPE, path, f"expected a bool, got {_show(value)}")
        return bool(value)

    def quick(self, raw, path, dims):
        return raw if type(raw) is bool else NOT_PLAIN

    def describe(self):
        return "bool"


@dataclass(frozen=True)
class Str(Spec):
    """A string of at most ``max_length`` characters.

    ``choices`` (a str Enum) restricts it to the enum's values and converts it to the
    enum member; ``validator`` (raising KeyFormatError) checks a format such as a sender.
    """

    max_length: int = MAX_STRING_LENGTH
    choices: type[enum.Enum] | None = None
    validator: Callable[[str], Any] | None = None

    def coerce(self, value, path):
        if not isinstance(value, str):
            raise _fail(Reject.WRONG_TYPE, path, f"expected a string, got {_show(value)}")
        if len(value) > self.max_length:
            raise _fail(
                Reject.TOO_LARGE, path, f"{len(value)} characters, over the limit {self.max_length}"
            )
        if self.choices is not None:
            try:
                return self.choices(value)
            except ValueError:
                allowed = ", ".join(str(c.value) for c in self.choices)
                detail = f"{_show(value)} is not one of {allowed}"
                raise _fail(Reject.BAD_VALUE, path, detail) from None
        return str(value)

    def check(self, value, path, dims):
        if self.validator is not None:
            try:
                self.validator(value)
            except KeyFormatError as error:
                raise _fail(Reject.BAD_VALUE, path, str(error)) from None

    def to_wire(self, value):
        return value.value if isinstance(value, enum.Enum) else value

    def quick(self, raw, path, dims):
        if type(raw) is not str or len(raw) > self.max_length:
            return NOT_PLAIN
        if self.choices is not None:
            return self.choices._value2member_map_.get(raw, NOT_PLAIN)
        if self.validator is not None:
            try:
                self.validator(raw)
            except KeyFormatError:
                return NOT_PLAIN
        return raw

    def describe(self):
        if self.choices is not None:
            return "str, one of " + ", ".join(f'"{c.value}"' for c in self.choices)
        return f"str (<= {self.max_length} chars)"


_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_FLOAT64 = np.dtype(FLOAT64)
_ITEMSIZE = {FLOAT64: _FLOAT64.itemsize}


@dataclass(frozen=True)
class Array(Spec):
    """A float64 array of a given shape: ints are fixed sizes, ``"H"`` or ``"H+1"`` symbolic.

    On the wire: a map ``{"dtype": "<f8", "shape": [...], "data": <raw bytes>}``,
    little-endian, C order.
    """

    shape: tuple[int | str, ...]
    dtypes: tuple[str, ...] = (FLOAT64,)

    def __post_init__(self):
        axes: list[int | tuple[str, int]] = []
        for dim in self.shape:
            if isinstance(dim, str):
                match = _DIM_PATTERN.fullmatch(dim)
                if match is None or match.group(1) not in DIMENSIONS:
                    raise ValueError(f"array dimension {dim!r} is not a declared symbol (+ offset)")
                axes.append((match.group(1), int(match.group(2) or 0)))
            else:
                axes.append(dim)
        object.__setattr__(self, "_axes", tuple(axes))  # parsed once: check() is on the hot path

    def coerce(self, value, path):
        if (
            isinstance(value, np.ndarray)
            and value.dtype == np.dtype(FLOAT64)
            and not value.flags.writeable
            and value.flags.c_contiguous
        ):
            return value
        try:
            array = np.asarray(value)
        except (ValueError, TypeError) as error:
            raise _fail(Reject.WRONG_TYPE, path, f"not an array: {error}") from None
        if array.dtype.kind not in "iuf":
            raise _fail(Reject.BAD_DTYPE, path, f"dtype {array.dtype} is not a real number type")
        array = np.array(array, dtype=FLOAT64, order="C", copy=True)
        array.setflags(write=False)
        return array

    def check(self, value, path, dims):
        if value.ndim != len(self.shape):
            raise _fail(Reject.SHAPE_MISMATCH, path, self._wrong_shape(value))
        if value.size > MAX_ARRAY_ELEMENTS:
            raise _fail(Reject.TOO_LARGE, path, f"{value.size} elements, over {MAX_ARRAY_ELEMENTS}")
        for axis, (actual, dim) in enumerate(zip(value.shape, self._axes)):
            if type(dim) is int:
                if actual != dim:
                    raise _fail(Reject.SHAPE_MISMATCH, path, self._wrong_shape(value))
                continue
            name, offset = dim
            dims.bind(name, actual - offset, f"{path}.shape[{axis}]")
        if not np.isfinite(value).all():
            raise _fail(Reject.NON_FINITE, path, "holds NaN or infinity")

    def quick(self, raw, path, dims):
        if type(raw) is not dict or raw.keys() != _ARRAY_KEYS or raw["dtype"] != FLOAT64:
            return NOT_PLAIN
        shape, data = raw["shape"], raw["data"]
        if type(shape) is not list or len(shape) != len(self._axes) or type(data) is not bytes:
            return NOT_PLAIN
        count = 1
        for axis, (actual, dim) in enumerate(zip(shape, self._axes)):
            if type(actual) is not int or actual < 0:
                return NOT_PLAIN
            if type(dim) is int:
                if actual != dim:
                    return NOT_PLAIN
            else:
                name, offset = dim
                try:
                    dims.bind(name, actual - offset, path)
                except InvalidMessage:
                    return NOT_PLAIN
            count *= actual
        if count > MAX_ARRAY_ELEMENTS or len(data) != 8 * count:
            return NOT_PLAIN
        value = np.frombuffer(data, dtype=_FLOAT64).reshape(shape)
        return value if np.isfinite(value).all() else NOT_PLAIN

    def _wrong_shape(self, value: np.ndarray) -> str:
        return f"shape {list(value.shape)}, expected {self.describe_shape()}"

    def from_wire(self, raw, path):
        if not isinstance(raw, dict):
            raise _fail(Reject.WRONG_TYPE, path, f"expected an array map, got {_show(raw)}")
        if raw.keys() != _ARRAY_KEYS:
            check_field_names(raw, ("dtype", "shape", "data"), path)
        dtype, shape, data = raw["dtype"], raw["shape"], raw["data"]
        if not isinstance(dtype, str):
            raise _fail(
                Reject.WRONG_TYPE, f"{path}.dtype", f"expected a string, got {_show(dtype)}"
            )
        if dtype not in self.dtypes:
            raise _fail(Reject.BAD_DTYPE, path, f"dtype {_show(dtype)} is not one of {self.dtypes}")
        if not isinstance(shape, list) or not all(
            type(n) is int and n >= 0 for n in shape
        ):
            raise _fail(
                Reject.WRONG_TYPE, f"{path}.shape", f"expected a list of sizes, got {_show(shape)}"
            )
        if not isinstance(data, bytes):
            raise _fail(Reject.WRONG_TYPE, f"{path}.data", f"expected bytes, got {_show(data)}")
        count = math.prod(shape)
        if count > MAX_ARRAY_ELEMENTS:
            raise _fail(Reject.TOO_LARGE, path, f"{count} elements, over {MAX_ARRAY_ELEMENTS}")
        itemsize = _ITEMSIZE[dtype]
        if len(data) != count * itemsize:
            raise _fail(
                Reject.SHAPE_MISMATCH, path,
                f"{len(data)} data bytes, shape {shape} needs {count * itemsize}",
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)

    def to_wire(self, value):
        data = (value if value.dtype == _FLOAT64 else value.astype(FLOAT64)).tobytes()
        return {"dtype": FLOAT64, "shape": list(value.shape), "data": data}

    def describe_shape(self) -> str:
        return "[" + ", ".join(str(d) for d in self.shape) + "]"

    def describe(self):
        return f"float64 {self.describe_shape()}"


@dataclass(frozen=True)
class FieldDoc:
    """What the schema knows of one field: its spec, unit and meaning."""

    spec: Spec
    unit: str
    doc: str


def wire(spec: Spec, unit: str, doc: str) -> Any:
    """Declare a dataclass field as a wire field (no default: every field is required)."""
    return dataclasses.field(metadata={"wire": FieldDoc(spec, unit, doc)})


_WIRE_FIELDS: dict[type, tuple[tuple[str, FieldDoc], ...]] = {}


def wire_fields(cls_or_instance: Any) -> tuple[tuple[str, FieldDoc], ...]:
    """The wire fields of a declared dataclass, in declaration order (computed once per class)."""
    cls = cls_or_instance if isinstance(cls_or_instance, type) else type(cls_or_instance)
    fields = _WIRE_FIELDS.get(cls)
    if fields is None:
        fields = tuple(
            (f.name, f.metadata["wire"]) for f in dataclasses.fields(cls) if "wire" in f.metadata
        )
        _WIRE_FIELDS[cls] = fields
    return fields


def normalise(instance: Any, prefix: str) -> None:
    """Coerce and check every wire field of a frozen dataclass instance, in place.

    Raises InvalidMessage naming the first field that breaks its spec.
    """
    dims = Dims()
    for name, spec, path in _field_paths(type(instance), prefix):
        value = spec.coerce(getattr(instance, name), path)
        spec.check(value, path, dims)
        object.__setattr__(instance, name, value)


_FIELD_PATHS: dict[tuple[type, str], tuple[tuple[str, Spec, str], ...]] = {}


def _field_paths(cls: type, prefix: str) -> tuple[tuple[str, Spec, str], ...]:
    """``(name, spec, "prefix.name")`` of each wire field (computed once per class and prefix)."""
    paths = _FIELD_PATHS.get((cls, prefix))
    if paths is None:
        paths = tuple((name, doc.spec, f"{prefix}.{name}") for name, doc in wire_fields(cls))
        _FIELD_PATHS[(cls, prefix)] = paths
    return paths


def quick_build(cls: type, raw: dict, prefix: str) -> Any:
    """An instance of ``cls`` from the wire fields in ``raw`` if every one is plainly valid, else None.

    What ``cls(**from_wire values)`` would build, without checking twice; None leaves
    the refusal (or the odd valid value, such as an int in a float field) to it.
    ``raw`` must hold every wire field of ``cls`` (other keys are not looked at).
    """
    dims = Dims()
    values = {}
    for name, spec, path in _field_paths(cls, prefix):
        value = spec.quick(raw[name], path, dims)
        if value is NOT_PLAIN:
            return None
        values[name] = value
    instance = cls.__new__(cls)
    instance.__dict__.update(values)  # frozen: no __setattr__; the values are checked
    return instance


def check_field_names(raw: dict, expected: tuple[str, ...], path: str) -> None:
    """Refuse a map whose keys are not exactly ``expected`` (missing first, then unknown)."""
    missing = [name for name in expected if name not in raw]
    if missing:
        raise _fail(Reject.MISSING_FIELD, path, f"missing {', '.join(missing)}")
    unknown = [name for name in raw if name not in expected]
    if unknown:
        shown = ", ".join(_show(name, 40) for name in unknown[:5])
        raise _fail(Reject.UNKNOWN_FIELD, path, f"unknown field(s) {shown}")
