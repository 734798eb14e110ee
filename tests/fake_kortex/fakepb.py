"""Strict stand-ins for protobuf messages and enums, for the fake kortex_api (no protobuf needed).

Like generated protobuf classes: setting an unknown field raises AttributeError; scalar fields check their
type; `float` fields hold what a protobuf `float` holds, the value rounded to float32 (the Kortex messages
declare float, never double); message and repeated fields cannot be assigned (use CopyFrom, add, append,
extend); enum wrappers have Name / Value; unset fields read as their defaults. `SerializeToString` /
`ParseFromString` carry messages of scalar fields (the error payload of a frame), in a format of their own.
"""

from __future__ import annotations

import json
import numbers

import numpy as np

SCALARS = {"int": 0, "float": 0.0, "str": "", "bool": False, "bytes": b""}


class EnumType:
    """Like protobuf's EnumTypeWrapper: Name(number), Value(name), keys(), values(), items()."""

    def __init__(self, name: str, values: dict[str, int]):
        self._name = name
        self._by_name = dict(values)
        self._by_number = {}
        for k, v in values.items():
            self._by_number.setdefault(v, k)  # aliases: the first name wins, as in protobuf

    def Name(self, number: int) -> str:
        try:
            return self._by_number[int(number)]
        except KeyError:
            raise ValueError(f"Enum {self._name} has no name defined for value {number!r}") from None

    def Value(self, name: str) -> int:
        try:
            return self._by_name[name]
        except KeyError:
            raise ValueError(f"Enum {self._name} has no value defined for name {name!r}") from None

    def keys(self):
        return list(self._by_name)

    def values(self):
        return list(self._by_name.values())

    def items(self):
        return list(self._by_name.items())


def define_enum(namespace: dict, name: str, values: dict[str, int]) -> EnumType:
    """An enum and its module-level constants, as protobuf generates them."""
    enum = EnumType(name, values)
    namespace[name] = enum
    namespace.update(values)
    return enum


def _check_scalar(owner: str, field: str, kind: str, value):
    if kind == "int" and isinstance(value, numbers.Integral):
        return int(value)
    if kind == "float" and isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(np.float32(value))  # a protobuf float is 32 bits on the wire and in the message
    if kind == "str" and isinstance(value, str):
        return value
    if kind == "bool" and isinstance(value, bool):
        return value
    if kind == "bytes" and isinstance(value, bytes):
        return value
    raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: {kind} "
                    f"(field {owner}.{field})")


class RepeatedScalar:
    def __init__(self, owner: str, field: str, kind: str):
        self._owner, self._field, self._kind, self._items = owner, field, kind, []

    def append(self, value) -> None:
        self._items.append(_check_scalar(self._owner, self._field, self._kind, value))

    def extend(self, values) -> None:
        for v in values:
            self.append(v)

    def __len__(self):
        return len(self._items)

    def __iter__(self):
        return iter(list(self._items))

    def __getitem__(self, i):
        return self._items[i]

    def __delitem__(self, i):
        del self._items[i]

    def __eq__(self, other):
        return list(self) == list(other)

    def __repr__(self):
        return repr(self._items)


class RepeatedMessage:
    def __init__(self, cls):
        self._cls, self._items = cls, []

    def add(self, **fields):
        msg = self._cls(**fields)
        self._items.append(msg)
        return msg

    def append(self, msg) -> None:
        if not isinstance(msg, self._cls):
            raise TypeError(f"expected {self._cls.__name__}, got {type(msg).__name__}")
        self.add().CopyFrom(msg)

    def extend(self, msgs) -> None:
        for m in msgs:
            self.append(m)

    def __len__(self):
        return len(self._items)

    def __iter__(self):
        return iter(list(self._items))

    def __getitem__(self, i):
        return self._items[i]

    def __delitem__(self, i):
        del self._items[i]

    def __repr__(self):
        return repr(self._items)


class Message:
    """Subclasses declare FIELDS: name → "int" | "float" | "str" | "bool" | a Message subclass, or
    ("repeated", one of those)."""

    FIELDS: dict = {}
    __slots__ = ("_values",)

    def __init__(self, **fields):
        object.__setattr__(self, "_values", {})
        for k, v in fields.items():
            setattr(self, k, v)

    @classmethod
    def _spec(cls, name: str):
        try:
            return cls.FIELDS[name]
        except KeyError:
            raise AttributeError(f'Protocol message {cls.__name__} has no "{name}" field.') from None

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        spec = type(self)._spec(name)
        values = object.__getattribute__(self, "_values")
        if name not in values:
            if isinstance(spec, tuple):
                kind = spec[1]
                values[name] = RepeatedMessage(kind) if isinstance(kind, type) else \
                    RepeatedScalar(type(self).__name__, name, kind)
            elif isinstance(spec, type):
                values[name] = spec()
            else:
                return SCALARS[spec]
        return values[name]

    def __setattr__(self, name: str, value) -> None:
        spec = type(self)._spec(name)
        if isinstance(spec, (tuple, type)):
            raise AttributeError(f"Assignment not allowed to field \"{name}\" in protocol message object.")
        self._values[name] = _check_scalar(type(self).__name__, name, spec, value)

    def CopyFrom(self, other) -> None:
        if type(other) is not type(self):
            raise TypeError(f"Parameter to CopyFrom() must be instance of same class: expected "
                            f"{type(self).__name__} got {type(other).__name__}.")
        self._values.clear()
        for name, spec in self.FIELDS.items():
            if name not in other._values:
                continue
            v = other._values[name]
            if isinstance(spec, tuple):
                target = getattr(self, name)
                if isinstance(v, RepeatedMessage):
                    target.extend(v)
                else:
                    target.extend(list(v))
            elif isinstance(spec, type):
                getattr(self, name).CopyFrom(v)
            else:
                self._values[name] = v

    def HasField(self, name: str) -> bool:
        spec = type(self)._spec(name)
        if isinstance(spec, tuple):
            raise ValueError(f'Protocol message has no singular "{name}" field.')
        v = self._values.get(name)
        if isinstance(spec, type):
            return v is not None and bool(v.ListFields())
        return v is not None

    def ListFields(self):
        out = []
        for name in self.FIELDS:
            v = self._values.get(name)
            if v is None:
                continue
            if isinstance(v, Message) and not v.ListFields():
                continue
            if isinstance(v, (RepeatedMessage, RepeatedScalar)) and not len(v):
                continue
            out.append((name, v))
        return out

    def __eq__(self, other):
        return type(other) is type(self) and self.ListFields() == other.ListFields()

    def SerializeToString(self) -> bytes:
        out = {}
        for name, v in self.ListFields():
            if not isinstance(self.FIELDS[name], str) or self.FIELDS[name] == "bytes":
                raise TypeError(f"this test double serialises scalar fields only, not {type(self).__name__}.{name}")
            out[name] = v
        return json.dumps(out).encode()

    def ParseFromString(self, data: bytes) -> int:
        try:
            values = json.loads(bytes(data).decode())
        except (UnicodeDecodeError, ValueError):
            raise ValueError(f"Error parsing message of type {type(self).__name__}") from None
        self._values.clear()
        for name, v in values.items():
            setattr(self, name, v)
        return len(data)

    def __repr__(self):
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.ListFields())})"


def message(name: str, fields: dict) -> type:
    return type(name, (Message,), {"FIELDS": fields, "__slots__": ()})
