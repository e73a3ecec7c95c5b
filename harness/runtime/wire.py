"""The isolated agents' wire format: values of the agent API as JSON, and back, exactly.

One codec for both sides of the JSON-lines protocol (``docs/agent-protocol.md``): the
harness sends specs, observations (their perception included), model answers and navigation
graphs; an agent sends actions, model calls (messages) and memo values. It is generic over
frozen dataclasses, so a field added to a perception type crosses without a change here:

- JSON's own types stay as they are (a float is written as its ``repr``, which reads back as
  the same float; NaN and the infinities as JSON's common extension);
- a tuple of one dataclass of scalar fields (a viewpoint's detections) as columns (``$dcs``);
- a tuple (``$ts`` when its items are all strings and numbers), frozenset, set, bytes, ``MappingProxyType``, a dict with a key that is not a string
  (or starts with ``$``), a numpy array or scalar (dtype, shape and raw bytes: exact), an enum
  member and a dataclass become one-key objects ``{"$t": ...}``, ``{"$dc": ...}``, ...;
- a dataclass or enum is named ``module:qualname`` and is rebuilt only when its module is in
  the decoder's allowlist (the agent API's types: ``WIRE_MODULES``), through its constructor
  (init fields only; what ``__post_init__`` derives, it derives again);
- a lazily built value of a perception type: a ``Deferred`` sequence goes as the tuple it
  stands for, or, from an ``Encoder(packed=True)`` (to a built-in agent's process), a lookup's
  detections and masks as the rows they are built from (``$lz``: numpy columns,
  ``cache.perception.packed``), built on the other side only when read; ``ViewImages`` as its
  36 images (read now, for this viewpoint).

Anything else is a ``WireError`` naming the type and where it was met.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import functools
import importlib
import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import MappingProxyType
from typing import Any

import numpy as np

from harness.core.errors import HarnessError

#: Modules whose dataclasses and enums a decoder rebuilds by default: the agent API's types.
WIRE_MODULES: frozenset[str] = frozenset({
    "harness.runtime.env", "harness.runtime.agent_api", "cache.perception.types", "cache.perception.proposals",
    "cache.llm.types"})
#: What a privileged agent (the oracle) is sent besides: episodes and references.
PRIVILEGED_MODULES: frozenset[str] = frozenset({"harness.world.types", "harness.references.paths"})


class WireError(HarnessError):
    """A value cannot cross the agent protocol (an unknown type, a class outside the
    allowlist, a malformed tagged object)."""


def _name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


# Lazily built perception values: class name -> (to a plain value, back). Keyed by name so
# that this module imports no perception code; a renamed class is a WireError, not a guess.
def _images_out(v: Any) -> Any:
    return [v.scan, v.viewpoint, tuple(v.all())]


def _images_in(payload: Any) -> Any:
    from cache.perception.types import ViewImages

    scan, viewpoint, images = payload
    fixed = tuple(images)
    return ViewImages(scan, viewpoint, lambda s, vp: fixed)


#: A lookup's lazily built sequence: it crosses as the rows it is built from when it has them
#: (``Deferred.packed``), and is a ``Deferred`` on the other side too.
_DEFERRED = "cache.perception.types:Deferred"

_MATERIALISED: dict[str, tuple[Callable[[Any], Any], Callable[[Any], Any]]] = {
    "cache.perception.types:ViewImages": (_images_out, _images_in),
}


class Encoder:
    """Values -> JSON-able values (``encode``) and JSON text (``dumps``).

    packed: a lookup's ``Deferred`` detections and masks go as the rows they are built from
    (``$lz``), for a process that decodes with this module (a built-in agent's); without it
    they go as the tuples they stand for (``$dcs``), as the protocol documents them."""

    def __init__(self, packed: bool = False) -> None:
        self._fields: dict[type, tuple[str, ...]] = {}
        self.packed = packed
        #: id -> (the frozenset, its number): large frozensets already sent (``packed``)
        self._sent: dict[int, tuple[frozenset[Any], int]] = {}
        self._keys: set[str] = set()  # dict keys known to go as they are (``_plain_keys``)
        #: a dataclass seen -> its name, its init fields
        self._dataclasses: dict[type, tuple[str, tuple[str, ...]]] = {}

    def forget(self) -> None:
        """Send every large frozenset in full again (the other side is a new process)."""
        self._sent.clear()

    def dumps(self, value: Any) -> str:
        return json.dumps(self.encode(value), separators=(",", ":"), ensure_ascii=False)

    def encode(self, v: Any, where: str = "value") -> Any:
        if v is None or v is True or v is False:
            return v
        t = type(v)
        if t is str or t is int or t is float:
            return v
        if t is list:
            if _plain(v):
                return v
            return [self.encode(x, where) for x in v]
        if t is tuple:
            if _plain(v):  # a mask's run lengths, a box: no item needs a look of its own
                return {"$ts": list(v)}
            cols = self._columns(v)
            if cols is not None:
                return cols
            return {"$t": [self.encode(x, where) for x in v]}
        if t is dict:
            if self._plain_keys(v):
                leaves = _LEAVES
                return {k: x if type(x) in leaves else self.encode(x, where)
                        for k, x in v.items()}
            return {"$d": [[self.encode(k, where), self.encode(x, where)] for k, x in v.items()]}
        seen = self._dataclasses.get(t)
        if seen is not None:  # the dataclasses seen before, the most of a message
            f = {}
            leaves = _LEAVES
            for n in seen[1]:
                x = getattr(v, n)
                f[n] = x if type(x) in leaves else self.encode(x, where)
            return {"$dc": seen[0], "f": f}
        return self._other(v, t, where)

    def _plain_keys(self, d: dict[Any, Any]) -> bool:
        """Whether every key of ``d`` is a str that does not start with "$" (a JSON object's
        key as it is): checked once per key, the keys seen kept (the same few come in every
        message)."""
        new = d.keys() - self._keys
        if not new:
            return True
        for k in new:
            if type(k) is not str or k.startswith("$"):
                return False
        if len(self._keys) < KEYS_CAP:
            self._keys |= new
        return True

    def _items(self, v: frozenset[Any] | set[Any], where: str) -> list[Any]:
        ordered = _ordered(v)
        return ordered if _plain(ordered) else [self.encode(x, where) for x in ordered]

    def _interned(self, v: frozenset[Any], items: list[Any]) -> dict[str, Any]:
        """A large frozenset (a scan's detector vocabulary, in every observation of its
        viewpoints) in full the first time, ``{"$fsd": [number, items]}``; ``encode`` sends
        it as ``{"$fsr": number}`` after that: the same object goes again and again, and
        its items were most of an isolated replay's encoding and decoding. Kept alive here,
        so its id is not reused."""
        if len(self._sent) >= INTERN_CAP:
            return {"$fs": items}
        n = len(self._sent)
        self._sent[id(v)] = (v, n)
        return {"$fsd": [n, items]}

    def _init_fields(self, t: type) -> tuple[str, ...]:
        """A dataclass's init fields, in order (what its constructor takes back)."""
        names = self._fields.get(t)
        if names is None:
            names = tuple(f.name for f in dataclasses.fields(t) if f.init)
            self._fields[t] = names
        return names

    def _columns(self, items: tuple[Any, ...]) -> dict[str, Any] | None:
        """A tuple of one dataclass whose fields are all scalars, None or tuples of scalars
        (a viewpoint's detections, its proposals) as columns, ``{"$dcs": [class, {field:
        values}, tuple fields, count]}``: one list per field instead of one tagged object per
        item, which was most of an isolated replay's encoding and decoding. None when the
        items are not such."""
        if len(items) < 2:
            return None
        t0 = type(items[0])
        if not dataclasses.is_dataclass(t0) or isinstance(items[0], type):
            return None
        for x in items:
            if type(x) is not t0:
                return None
        names = self._init_fields(t0)
        cols: dict[str, list[Any]] = {}
        tuples: list[str] = []
        for n in names:
            col = [getattr(x, n) for x in items]
            kinds = {type(c) for c in col}
            if kinds <= _COLUMN_SCALARS:
                cols[n] = col
            elif kinds == {tuple} and all(_plain(c) for c in col):
                cols[n] = [list(c) for c in col]
                tuples.append(n)
            else:
                return None
        return {"$dcs": [_name(t0), cols, tuples, len(items)]}

    def _other(self, v: Any, t: type, where: str) -> Any:
        if isinstance(v, enum.Enum):
            return {"$e": [_name(t), self.encode(v.value, where)]}
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            # ``where`` is not extended per field: formatting it for every field of every
            # detection was a third of the encoding
            self._dataclasses[t] = (_name(t), self._init_fields(t))
            return self.encode(v, where)
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            if a.dtype.hasobject:
                raise WireError(f"{where}: an object array cannot cross the agent protocol")
            return {"$nd": [a.dtype.str, list(a.shape), base64.b64encode(a.tobytes()).decode(),
                            bool(v.flags.writeable)]}
        if isinstance(v, np.generic):
            return {"$ns": [v.dtype.str, base64.b64encode(v.tobytes()).decode()]}
        if isinstance(v, bytes | bytearray):
            return {"$b": base64.b64encode(bytes(v)).decode()}
        if isinstance(v, frozenset | set):
            if self.packed and isinstance(v, frozenset) and len(v) >= INTERN_MIN:
                seen = self._sent.get(id(v))
                if seen is not None and seen[0] is v:
                    return {"$fsr": seen[1]}
                return self._interned(v, self._items(v, where))
            return {"$fs" if isinstance(v, frozenset) else "$set": self._items(v, where)}
        if isinstance(v, MappingProxyType):
            return {"$mp": self.encode(dict(v), where)}
        if isinstance(v, str):  # a str subclass that is no enum
            return str(v)
        if isinstance(v, bool | int):
            return int(v)
        if isinstance(v, float):
            return float(v)
        name = _name(t)
        if name == _DEFERRED and self.packed:
            packed = v.packed()
            if packed is not None:  # its rows, built on the other side if read there
                return {"$lz": [packed[0], self.encode(packed[1], where)]}
        adapter = _MATERIALISED.get(name)
        if adapter is not None:
            return {"$m": [name, self.encode(adapter[0](v), where)]}
        if isinstance(v, Sequence):  # a lazily built sequence (Deferred): its tuple
            return self.encode(tuple(v), where)
        if isinstance(v, Mapping):
            return self.encode(dict(v), where)
        raise WireError(f"{where}: a {t.__module__}.{t.__qualname__} cannot cross the agent "
                        "protocol (plain data and the agent API's dataclasses only)")


#: A frozenset of at least this many items crosses once per process (``Encoder._interned``),
#: at most this many of them.
INTERN_MIN = 64
INTERN_CAP = 1024
KEYS_CAP = 4096
_SCALARS = frozenset({str, int, float})
#: Values JSON carries as they are (``encode`` and ``decode`` need not look at them).
_LEAVES = frozenset({str, int, float, bool, type(None)})
#: What a column of ``Encoder._columns`` may hold as it is (JSON gives each back exactly).
_COLUMN_SCALARS = frozenset({str, int, float, bool, type(None)})


def _plain(items: list[Any] | tuple[Any, ...]) -> bool:
    """Whether every item is a str, int or float (exactly: no bool, enum or subclass)."""
    scalars = _SCALARS
    for x in items:
        if type(x) not in scalars:
            return False
    return True


def _ordered(items: Iterable[Any]) -> list[Any]:
    """A set's items in a stable order (sorted when they sort), so the bytes do not depend on
    the process's string hashing."""
    out = list(items)
    try:
        return sorted(out)
    except TypeError:
        return out


def _dtype(spec: Any) -> np.dtype[Any]:
    """A numpy dtype from its ``str`` (no object fields: raw bytes are never pointers)."""
    if not isinstance(spec, str):
        raise WireError(f"malformed dtype {str(spec)[:40]!r}")
    dt = np.dtype(spec)
    if dt.hasobject:
        raise WireError(f"dtype {spec[:40]!r} holds objects: not on the agent protocol")
    return dt


@functools.cache
def _wire_classes(module: str) -> dict[str, type]:
    """qualname -> class, for the dataclasses and enums ``module`` defines at its top level
    (not those it imports)."""
    mod = importlib.import_module(module)
    return {v.__qualname__: v for v in vars(mod).values()
            if isinstance(v, type) and v.__module__ == module
            and (dataclasses.is_dataclass(v) or issubclass(v, enum.Enum))}


class Decoder:
    """JSON-able values -> values, rebuilding only the dataclasses and enums that ``modules``
    define (``_wire_classes``)."""

    def __init__(self, modules: Iterable[str] = WIRE_MODULES) -> None:
        self.modules = frozenset(modules)
        self._classes: dict[str, type] = {}
        self._interned: list[frozenset[Any]] = []  # ``$fsd`` values, by number

    def loads(self, text: str | bytes) -> Any:
        return self.decode(json.loads(text))

    def _cls(self, name: str, kind: str) -> type:
        """The class ``name`` (``module:qualname``): only a dataclass (``kind`` "dataclass")
        or an enum ("enum") *defined* in an allowlisted module, looked up by its exact name
        among that module's own classes. Never an attribute path: ``module:a.b`` could reach
        any class the module imports (``subprocess.Popen`` through numpy), and the decoder
        calls what it finds."""
        cls = self._classes.get(name)
        if cls is None:
            if not isinstance(name, str) or ":" not in name:
                raise WireError(f"malformed class name {str(name)[:80]!r}")
            module, qual = name.split(":", 1)
            if module not in self.modules:
                raise WireError(f"class {name[:120]} is not one the agent protocol carries "
                                f"(modules: {', '.join(sorted(self.modules))})")
            found = _wire_classes(module).get(qual)
            if found is None:
                raise WireError(f"no class {name[:120]} (the agent protocol carries the "
                                f"dataclasses and enums that {module} defines)")
            self._classes[name] = cls = found
        if kind == "enum" and not issubclass(cls, enum.Enum):
            raise WireError(f"{name} is not an enum")
        if kind == "dataclass" and not dataclasses.is_dataclass(cls):
            raise WireError(f"{name} is not a dataclass")
        return cls

    def decode(self, v: Any) -> Any:
        t = type(v)
        leaves = _LEAVES
        if t is list:
            return [x if type(x) in leaves else self.decode(x) for x in v]
        if t is not dict:
            return v
        if len(v) == 1 or (len(v) == 2 and "$dc" in v):
            for tag, payload in v.items():
                if tag.startswith("$"):
                    return self._tagged(tag, payload, v)
        return {k: x if type(x) in leaves else self.decode(x) for k, x in v.items()}

    def _tagged(self, tag: str, p: Any, whole: dict[str, Any]) -> Any:
        try:
            if tag == "$ts":
                return tuple(p)
            if tag == "$t":
                return tuple([self.decode(x) for x in p])
            if tag == "$dc":
                cls = self._cls(p, "dataclass")
                leaves = _LEAVES
                return cls(**{k: x if type(x) in leaves else self.decode(x)
                              for k, x in whole["f"].items()})
            if tag == "$dcs":
                name, cols, tuples, count = p
                cls = self._cls(name, "dataclass")
                for n in tuples:
                    cols[n] = [tuple(x) for x in cols[n]]
                names = list(cols)
                if any(len(cols[n]) != count for n in names):
                    raise WireError(f"malformed $dcs value: columns of another length than "
                                    f"{count}")
                return tuple(cls(**dict(zip(names, row, strict=True)))
                             for row in zip(*(cols[n] for n in names), strict=True))
            if tag == "$d":
                return {self.decode(k): self.decode(x) for k, x in p}
            if tag == "$e":
                return self._cls(p[0], "enum")(self.decode(p[1]))
            if tag == "$nd":
                dtype, shape, data, writeable = p
                a = np.frombuffer(base64.b64decode(data), dtype=_dtype(dtype)).reshape(shape)
                return a.copy() if writeable else a  # frombuffer's array is read-only
            if tag == "$ns":
                return np.frombuffer(base64.b64decode(p[1]), dtype=_dtype(p[0]))[0]
            if tag == "$b":
                return base64.b64decode(p)
            if tag == "$fs":
                return frozenset(self.decode(_items(tag, p)))
            if tag == "$fsd":
                n, items = p
                items = _items(tag, items)
                if n != len(self._interned):
                    raise WireError(f"$fsd number {str(n)[:20]} out of order (expected "
                                    f"{len(self._interned)})")
                value = frozenset(self.decode(items))
                self._interned.append(value)
                return value
            if tag == "$fsr":
                if type(p) is not int or not 0 <= p < len(self._interned):
                    raise WireError(f"$fsr {str(p)[:20]}: no such frozenset was sent")
                return self._interned[p]
            if tag == "$set":
                return {self.decode(x) for x in p}
            if tag == "$mp":
                return MappingProxyType(self.decode(p))
            if tag == "$lz":
                kind, parts = p
                if _DEFERRED.split(":", 1)[0] not in self.modules:
                    raise WireError(f"no packed sequences here ({kind!r})")
                from cache.perception.packed import BUILDERS, unpack

                if kind not in BUILDERS:
                    raise WireError(f"unknown packed sequence {kind!r}")
                return unpack(kind, self.decode(parts))
            if tag == "$m":
                name, payload = p
                adapter = _MATERIALISED.get(name)
                if adapter is None or name.split(":", 1)[0] not in self.modules:
                    raise WireError(f"no materialised type {name}")
                return adapter[1](self.decode(payload))
        except WireError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError) as e:
            raise WireError(f"malformed {tag} value: {type(e).__name__}: {e}") from None
        raise WireError(f"unknown tag {tag!r}")


def _items(tag: str, p: Any) -> list[Any]:
    if type(p) is not list:
        raise WireError(f"malformed {tag} value: items must be a list")
    return p


def error_payload(e: BaseException) -> dict[str, str]:
    """An exception as the protocol carries it: its class's module and name, its text."""
    t = type(e)
    return {"module": t.__module__, "type": t.__qualname__, "message": str(e)}
