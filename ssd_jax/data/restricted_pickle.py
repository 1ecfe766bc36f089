"""A pickle interpreter for untrusted files: plain data only, bounded nesting, bounded expansion.

``RestrictedUnpickler`` reads one pickle with its own loop over
``pickletools.genops`` (pure Python, no recursion), never with ``pickle``'s
own unpickler. It builds only:

- numbers, strings, bytes, ``None``, booleans;
- tuples, lists and dicts whose keys are strings or ints in [-2**63, 2**63);
- globals the caller's ``find_global`` resolves, called by REDUCE only;
- persistent ids, if the caller gives ``persistent_load``; BUILD, if it gives ``build``.

Every other opcode (object creation by INST/OBJ/NEWOBJ, sets, extension codes,
out-of-band buffers) is refused before it runs.

Limits, each refused with a ``DataError`` naming the file and the byte offset:

- nesting deeper than ``max_depth`` containers;
- more than ``max_stack`` values and marks on the stack at once: a file of
  one-byte opcodes that each push a value (8 MB of EMPTY_LIST) is refused
  after ``max_stack`` of them, in time and memory bounded by the limit, not
  by the file;
- more than ``max_memo`` memo entries, so memoizing and popping values
  cannot keep a value alive per few bytes of file either;
- ``max_weight``: the size the data would have if every memo reference were a
  copy (1 per number, 1 + length per string or bytes, 1 + the sum of the parts
  per container or REDUCE result, what ``persistent_load`` reports for a
  persistent id). A "billion laughs" file, small on disk but referencing one
  object a million times, exceeds it while it is read;
- a container changed after it was placed in another one. ``pickle`` never
  writes that except for self-referencing data, so the depth and weight of
  every value are final once it is used, and no value can contain itself.

The stream must be in memory (``io.BytesIO``, ``mmap``): their reads return at
most what remains, so a length field larger than the data allocates nothing
and is refused as a truncated pickle.
"""

from __future__ import annotations

import dataclasses
import io
import mmap
import pickletools
import struct
from pathlib import Path
from typing import Any, Callable

from ssd_jax.data.scene import DataError

MAX_KEY_INT = 2**63  # int dict keys lie in [-MAX_KEY_INT, MAX_KEY_INT): at most 8 share a hash
HIGHEST_PROTOCOL = 5


@dataclasses.dataclass(slots=True)
class _Slot:
    """One value on the interpreter's stack or in its memo, with its accounting.

    kind: 'leaf', 'tuple', 'list', 'dict', 'global' or 'object' (a REDUCE or persistent-id result).
    depth: containers on the longest path down from this value (0 for a leaf).
    weight: size of the value with every memo reference counted as a copy.
    sealed: placed in a container or used as an argument; no longer changeable.
    """

    value: Any
    kind: str
    depth: int
    weight: int
    sealed: bool = False


LEAF_OPCODES = {
    "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT",
    "STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE", "SHORT_BINUNICODE",
    "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8",
}
CONSTANT_OPCODES = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}
PUT_OPCODES = {"PUT", "BINPUT", "LONG_BINPUT"}
GET_OPCODES = {"GET", "BINGET", "LONG_BINGET"}


def _leaf_weight(value) -> int:
    return 1 + len(value) if isinstance(value, (str, bytes)) else 1


class RestrictedUnpickler:
    """Reads one pickle into plain data (see the module docstring for what it builds and refuses).

    Args:
      path: the file, for messages.
      find_global: (module, name) -> the object a GLOBAL stands for; raises DataError to refuse.
      refusal: what -> the DataError for refused content ("a global 'os.system'", ...).
      max_depth: the deepest nesting of containers allowed.
      max_weight: the largest weight of any value (module docstring).
      max_stack: the most values and marks on the stack at once.
      max_memo: the most memo entries.
      persistent_load: pid -> (value, weight); None refuses persistent ids.
      build: (value, state) -> the value after BUILD; None refuses BUILD.
    """

    def __init__(
        self,
        path: Path,
        find_global: Callable[[str, str], Any],
        refusal: Callable[[str], DataError],
        max_depth: int,
        max_weight: int,
        max_stack: int,
        max_memo: int,
        persistent_load: Callable[[Any], tuple[Any, int]] | None = None,
        build: Callable[[Any, Any], Any] | None = None,
    ):
        self._path = path
        self._find_global = find_global
        self._refusal = refusal
        self._max_depth = max_depth
        self._max_weight = max_weight
        self._max_stack = max_stack
        self._max_memo = max_memo
        self._persistent_load = persistent_load
        self._build = build
        self._handlers = {
            "MARK": self._mark, "POP": self._pop_op, "POP_MARK": self._pop_mark_op, "DUP": self._dup,
            "EMPTY_TUPLE": lambda _: self._push_container("tuple", []),
            "TUPLE1": lambda _: self._push_container("tuple", self._pop_many(1)),
            "TUPLE2": lambda _: self._push_container("tuple", self._pop_many(2)),
            "TUPLE3": lambda _: self._push_container("tuple", self._pop_many(3)),
            "TUPLE": lambda _: self._push_container("tuple", self._pop_mark()),
            "EMPTY_LIST": lambda _: self._push_container("list", []),
            "LIST": lambda _: self._push_container("list", self._pop_mark()),
            "EMPTY_DICT": lambda _: self._push_container("dict", []),
            "DICT": lambda _: self._push_container("dict", self._pop_mark()),
            "APPEND": lambda _: self._extend(self._pop_many(1), "list"),
            "APPENDS": lambda _: self._extend(self._pop_mark(), "list"),
            "SETITEM": lambda _: self._extend(self._pop_many(2), "dict"),
            "SETITEMS": lambda _: self._extend(self._pop_mark(), "dict"),
            "MEMOIZE": lambda _: self._memoize(len(self._memo)),
            "GLOBAL": lambda arg: self._push_global(*arg.split(" ", 1)),
            "STACK_GLOBAL": self._stack_global, "REDUCE": self._reduce, "BUILD": self._build_op,
            "BINPERSID": lambda _: self._persistent(self._pop()), "PERSID": self._persid_text,
            "PROTO": self._proto, "FRAME": lambda _: None,
        }
        self._stack: list[_Slot] = []
        self._marks: list[int] = []
        self._memo: dict[int, _Slot] = {}
        self._position = 0

    def load(self, stream: io.BytesIO | mmap.mmap) -> Any:
        """The value of the pickle at the stream's position; leaves the stream just after its STOP."""
        self._stack, self._marks, self._memo = [], [], {}
        try:
            for opcode, arg, position in pickletools.genops(stream):
                self._position = position
                if opcode.name == "STOP":
                    return self._stop()
                self._dispatch(opcode.name, arg)
        except DataError:
            raise
        except (ValueError, struct.error, OverflowError, UnicodeError) as error:
            raise self._malformed(f"{type(error).__name__}: {error}") from None
        raise self._malformed("no STOP opcode")  # genops ends only at STOP or by raising

    def _dispatch(self, name: str, arg) -> None:
        if name in LEAF_OPCODES:
            self._push(_Slot(arg, "leaf", 0, _leaf_weight(arg)))
        elif name in CONSTANT_OPCODES:
            self._push(_Slot(CONSTANT_OPCODES[name], "leaf", 0, 1))
        elif name in PUT_OPCODES:
            self._memoize(arg)
        elif name in GET_OPCODES:
            if arg not in self._memo:
                raise self._malformed(f"memo entry {arg} read before it was written")
            self._push(self._memo[arg])
        elif name in self._handlers:
            self._handlers[name](arg)
        else:
            raise self._refusal(f"pickle opcode {name} at byte {self._position}")

    def _malformed(self, reason: str) -> DataError:
        return DataError(f"{self._path}: not a readable pickle (at byte {self._position}: {reason})")

    def _memoize(self, index: int) -> None:
        if index not in self._memo and len(self._memo) >= self._max_memo:
            raise DataError(f"{self._path}: more than {self._max_memo} memo entries, the limit for this file "
                            f"(at byte {self._position})")
        self._memo[index] = self._top()

    # stack
    def _floor(self) -> int:
        return self._marks[-1] if self._marks else 0

    def _check_room(self) -> None:
        """Refuses one more value or mark where the stack already holds ``max_stack``."""
        if len(self._stack) + len(self._marks) >= self._max_stack:
            raise DataError(f"{self._path}: more than {self._max_stack} values on the pickle's stack at once, "
                            f"the limit for this file (at byte {self._position})")

    def _push(self, slot: _Slot) -> None:
        self._check_limits(slot)
        self._check_room()
        self._stack.append(slot)

    def _check_limits(self, slot: _Slot) -> None:
        if slot.depth > self._max_depth:
            raise DataError(
                f"{self._path}: containers nested deeper than {self._max_depth} levels "
                f"(at byte {self._position})"
            )
        if slot.weight > self._max_weight:
            raise DataError(
                f"{self._path}: memo references expand the data past {self._max_weight} bytes, "
                f"the limit for this file (at byte {self._position})"
            )

    def _top(self) -> _Slot:
        if len(self._stack) <= self._floor():
            raise self._malformed("stack empty")
        return self._stack[-1]

    def _pop(self) -> _Slot:
        slot = self._top()
        self._stack.pop()
        return slot

    def _pop_many(self, count: int) -> list[_Slot]:
        if len(self._stack) - self._floor() < count:
            raise self._malformed(f"{count} values needed on the stack")
        items = self._stack[-count:]
        del self._stack[-count:]
        return items

    def _pop_mark(self) -> list[_Slot]:
        if not self._marks:
            raise self._malformed("no MARK")
        start = self._marks.pop()
        items = self._stack[start:]
        del self._stack[start:]
        return items

    def _mark(self, _) -> None:
        self._check_room()
        self._marks.append(len(self._stack))

    def _pop_op(self, _) -> None:
        if len(self._stack) > self._floor():
            self._stack.pop()
        else:
            self._pop_mark()

    def _pop_mark_op(self, _) -> None:
        self._pop_mark()

    def _dup(self, _) -> None:
        self._push(self._top())

    # containers
    def _key(self, slot: _Slot):
        value = slot.value
        if slot.kind != "leaf" or type(value) not in (str, int):
            raise self._refusal(f"a dict key of type {type(value).__name__} at byte {self._position}")
        if type(value) is int and not -MAX_KEY_INT <= value < MAX_KEY_INT:
            raise self._refusal(f"an int dict key outside [-2**63, 2**63) at byte {self._position}")
        return value

    def _pairs(self, items: list[_Slot]) -> list[tuple[Any, Any]]:
        if len(items) % 2:
            raise self._malformed("a dict item without a value")
        return [(self._key(k), v.value) for k, v in zip(items[::2], items[1::2])]

    def _push_container(self, kind: str, items: list[_Slot]) -> None:
        for item in items:
            item.sealed = True
        slot = _Slot(
            None, kind, 1 + max((i.depth for i in items), default=0), 1 + sum(i.weight for i in items)
        )
        self._check_limits(slot)
        self._check_room()
        if kind == "tuple":
            slot.value = tuple(i.value for i in items)
        elif kind == "list":
            slot.value = [i.value for i in items]
        else:
            slot.value = dict(self._pairs(items))
        self._stack.append(slot)

    def _extend(self, items: list[_Slot], kind: str) -> None:
        """APPEND(S) / SETITEM(S): ``items`` into the container below them on the stack."""
        for item in items:
            item.sealed = True
        target = self._top()
        if target.kind != kind or not isinstance(target.value, (list, dict)):
            raise self._refusal(
                f"adding items to a {type(target.value).__name__} at byte {self._position}"
            )
        if target.sealed:
            raise self._refusal(
                f"a container changed after it was used (at byte {self._position}); "
                "pickle writes that only for self-referencing data"
            )
        target.depth = max(target.depth, 1 + max((i.depth for i in items), default=0))
        target.weight += sum(i.weight for i in items)
        self._check_limits(target)
        if kind == "list":
            target.value.extend(i.value for i in items)
        else:
            target.value.update(self._pairs(items))

    # globals, calls, persistent ids
    def _push_global(self, module: str, name: str) -> None:
        self._push(_Slot(self._find_global(module, name), "global", 0, 1))

    def _stack_global(self, _) -> None:
        module, name = self._pop_many(2)
        if not (isinstance(module.value, str) and isinstance(name.value, str)):
            raise self._malformed("STACK_GLOBAL needs two strings")
        self._push_global(module.value, name.value)

    def _reduce(self, _) -> None:
        function, arguments = self._pop_many(2)
        if function.kind != "global" or not callable(function.value):
            raise self._refusal(f"a call of a {type(function.value).__name__} at byte {self._position}")
        if arguments.kind != "tuple":
            raise self._malformed("REDUCE needs a tuple of arguments")
        arguments.sealed = True
        slot = _Slot(None, "object", arguments.depth, 1 + arguments.weight)
        self._check_limits(slot)
        try:
            slot.value = function.value(*arguments.value)
        except TypeError as error:  # a call with the wrong arguments
            raise self._malformed(f"REDUCE: {error}") from None
        if isinstance(slot.value, dict):
            slot.kind = "dict"
        self._stack.append(slot)

    def _build_op(self, _) -> None:
        state = self._pop()
        target = self._top()
        if self._build is None or target.sealed:
            raise self._refusal(
                f"BUILD (__setstate__) on a {type(target.value).__name__} at byte {self._position}"
            )
        state.sealed = True
        target.depth = max(target.depth, 1 + state.depth)
        target.weight += state.weight
        self._check_limits(target)
        target.value = self._build(target.value, state.value)

    def _persistent(self, pid: _Slot) -> None:
        if self._persistent_load is None:
            raise self._refusal(f"a persistent id at byte {self._position}")
        pid.sealed = True
        value, weight = self._persistent_load(pid.value)
        self._push(_Slot(value, "object", pid.depth, weight + pid.weight))

    def _persid_text(self, arg: str) -> None:
        self._persistent(_Slot(arg, "leaf", 0, _leaf_weight(arg)))

    def _proto(self, protocol: int) -> None:
        if protocol > HIGHEST_PROTOCOL:
            raise self._malformed(f"pickle protocol {protocol}")

    def _stop(self) -> Any:
        if self._marks or len(self._stack) != 1:
            raise self._malformed(f"STOP with {len(self._stack)} values and {len(self._marks)} marks")
        return self._stack.pop().value
