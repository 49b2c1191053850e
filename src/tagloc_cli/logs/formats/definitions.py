"""A log's typestore and its decoders: message definitions parsed, completed, compiled.

The typestore is built per log: the log's own definitions, completed with the default
typestore (ROS1 noetic + tf2_msgs, or ROS2 humble) for types the log does not define. So a
log without definitions, or with some missing, still reads. Messages are deserialized with
the typestore's compiled functions directly (the same functions rosbags' AnyReader calls).
"""

from __future__ import annotations

import functools
import struct
import weakref
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, cast

from rosbags.interfaces import Nodetype
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from tagloc_cli.errors import LogError

try:  # rosbags' ROS1 code generator alone (Ros1Deserializers); internals of rosbags 0.11
    from rosbags.serde.ros1 import generate_deserialize_ros1
    from rosbags.typesys.base import normalize_fieldname
    _GENERATOR = True
except ImportError:  # another layout of rosbags: its Typestore.get_msgdef, as before
    _GENERATOR = False
from tagloc_cli.logs.formats.base import why


def _closure(fielddefs: dict[str, Any], names: Iterable[str]) -> dict[str, Any]:
    """``names`` and every type they contain, from ``fielddefs``."""
    out: dict[str, Any] = {}
    stack = list(names)
    while stack:
        name = stack.pop()
        if name in out or name not in fielddefs:
            continue
        out[name] = fielddefs[name]
        stack.extend(_nested_names(fielddefs[name][1]))
    return out


def _nested_names(fields: Iterable[Any]) -> Iterable[str]:
    """The type names a definition's fields contain: a field of a type, or an array or
    sequence of one."""
    for _fname, (node, desc) in fields:
        if node == Nodetype.NAME:
            yield str(desc)
        elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE) and desc[0][0] == Nodetype.NAME:
            yield str(desc[0][1])


def compose_store(own: dict[str, Any], needed: Iterable[str], default: Callable[[], Typestore],
                  path: Path) -> Typestore:
    """The log's own definitions, completed from ``default()`` for the types they lack.

    PERF: ``default`` is called only when some type is missing: building the ROS1 noetic or
    ROS2 humble typestore costs ~0.1 s per process, and a log with all its definitions (every
    ROS1 bag, MCAP with schemas) never needs it."""
    typs = dict(own)
    missing = [n for n in needed if n not in typs]
    if missing:
        for name, fd in _closure(dict(default().fielddefs), missing).items():
            typs.setdefault(name, fd)
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(typs)
    except Exception as exc:  # conflicting or malformed definitions
        raise LogError(f"{str(path)!r}: message definitions cannot be used ({why(exc)})") from None
    return store


def parse_msgdef(fmt: str, data: str, msgtype: str) -> dict[str, Any]:
    """The types a connection's definition text gives (a fresh dict: callers update it).

    PERF: memoized per process: rosbags' PEG parser takes ~0.1 s for a bag's few definitions,
    and a batch or tune worker opens the same logs case after case (the result is plain
    nested tuples and lists, never modified by the callers)."""
    return dict(_parse_msgdef(fmt, data, msgtype))


@functools.lru_cache(maxsize=256)
def _parse_msgdef(fmt: str, data: str, msgtype: str) -> dict[str, Any]:
    if fmt == "idl":
        sep = "=" * 80 + "\n"
        typs: dict[str, Any] = {}
        if data.startswith(f"{sep}IDL: "):
            for part in data.split(sep)[1:]:
                _hdr, idl = part.split("\n", 1)
                typs.update(get_types_from_idl(idl))
        else:
            typs.update(get_types_from_idl(data))
        return typs
    return dict(get_types_from_msg(data, msgtype))


Decoder = Callable[[bytes | memoryview], Any]


class _Ros1Deserializer:
    """What a generated ROS1 deserializer reads of a type's Msgdef: its class and deserializer."""

    __slots__ = ("cls", "deserialize_ros1")

    def __init__(self, cls: Any, func: Callable[..., Any]) -> None:
        self.cls = cls
        self.deserialize_ros1 = func


class Ros1Deserializers:
    """A typestore's ROS1 deserializers alone, each type's made once with rosbags' own code
    generator, in the interface its generated code calls (``typestore.get_msgdef(name)
    .deserialize_ros1(rawdata, pos, cls, typestore)`` and ``max_sequence_length``).

    PERF: ``Typestore.get_msgdef`` generates and compiles fourteen functions per type (CDR and
    ROS1, (de)serializers, sizes, converters) where a reader needs one: a CameraInfo (four types)
    takes 12.5 ms to make against 1.4 ms here, paid by every process that reads one. The same
    generated function and message classes, so the same messages (tests compare both)."""

    def __init__(self, store: Typestore) -> None:
        # the store's definitions and classes, not the store: held here, the store would keep
        # itself alive as the key of _ROS1 (one typestore per log opened, for good, in a worker)
        self._fielddefs = store.fielddefs
        self._types = store.types
        self.max_sequence_length = store.max_sequence_length
        self._made: dict[str, _Ros1Deserializer] = {}

    def get_msgdef(self, typename: str) -> _Ros1Deserializer:
        made = self._made.get(typename)
        if made is None:
            fields = self._fielddefs[typename][1]  # KeyError for a type defined nowhere
            entries = [(normalize_fieldname(name), desc) for name, desc in fields]
            # this object stands for the typestore in the generated code: cast for the checker
            func = generate_deserialize_ros1(entries, cast(Any, self))
            made = _Ros1Deserializer(self._types[typename], func)
            self._made[typename] = made
            try:  # the types it contains now, as get_msgdef fails for an incomplete definition
                for name in _nested_names(fields):
                    self.get_msgdef(name)
            except Exception:
                del self._made[typename]
                raise
        return made


_ROS1: weakref.WeakKeyDictionary[Typestore, Ros1Deserializers] = weakref.WeakKeyDictionary()


def ros1_deserializers(store: Typestore) -> Ros1Deserializers:
    """``store``'s :class:`Ros1Deserializers` (one per typestore)."""
    got = _ROS1.get(store)
    if got is None:
        got = _ROS1[store] = Ros1Deserializers(store)
    return got


def _msgdef(ts: Any, msgtype: str, where: str) -> Any:
    """``ts.get_msgdef(msgtype)`` (a typestore or :class:`Ros1Deserializers`), a LogError for a
    definition naming a type that is defined nowhere."""
    try:
        return ts.get_msgdef(msgtype)
    except Exception as exc:
        raise LogError(f"{where}: message definition of {msgtype!r} is incomplete ({why(exc)})") from None


def make_decoder(store: Typestore, msgtype: str, encoding: str, where: str) -> Decoder:
    errors = (SerdeError, struct.error, UnicodeDecodeError, ValueError, IndexError, KeyError)
    if encoding == "ros1":
        # the generated code calls back into ``ts`` for nested types: our deserializers or,
        # without rosbags' generator, the typestore itself
        ts: Any = ros1_deserializers(store) if _GENERATOR else store
        made = _msgdef(ts, msgtype, where)
        cls, func = made.cls, made.deserialize_ros1

        def decode_ros1(raw: bytes | memoryview) -> Any:
            try:
                msg, pos = func(raw, 0, cls, ts)
            except errors as exc:
                raise LogError(f"{where}: corrupt message ({why(exc)})") from None
            if pos != len(raw):
                raise LogError(f"{where}: corrupt message (size {len(raw)}, decoded {pos})")
            return msg

        return decode_ros1

    msgdef = _msgdef(store, msgtype, where)
    cls = msgdef.cls
    le, be = msgdef.deserialize_cdr_le, msgdef.deserialize_cdr_be

    def decode_cdr(raw: bytes | memoryview) -> Any:
        if len(raw) < 4 or raw[0] != 0 or raw[1] > 1:
            raise LogError(f"{where}: corrupt message (bad CDR encapsulation header)")
        try:
            msg, pos = (le if raw[1] else be)(memoryview(raw)[4:], 0, cls, store)
        except errors as exc:
            raise LogError(f"{where}: corrupt message ({why(exc)})") from None
        if pos + 4 + 3 < len(raw):
            raise LogError(f"{where}: corrupt message (size {len(raw)}, decoded {pos + 4})")
        return msg

    return decode_cdr

