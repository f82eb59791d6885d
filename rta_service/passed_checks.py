"""Remember which build-time checks passed, per pair of live objects, so that a rebuild skips them.

A filter build checks each constraint against its system (the HOCBF relative
degree: several compiled probe evaluations, about 0.1 s a constraint); the
same constraint on the same system with the same parameters is built again
and again (tests, scenarios, agents sharing a model). :class:`PassedChecks`
runs such a check once per ``(a, b, key)`` and remembers only a pass:

- ``a`` and ``b`` are held by identity and weakly: an entry dies with
  either object, and a hit also checks that the weak reference still gives
  the very object asked about, so a freed object's recycled ``id`` never
  hits. Objects that cannot be weakly referenced are checked every time.
- ``key`` holds the values the check also depends on; :func:`value_key`
  makes one from a pytree of arrays and numbers (by type, dtype, shape and
  bytes: equal bytes, equal computation). A value it cannot capture (a
  tracer, an arbitrary object) gives ``None``: checked every time.
- A check that raises is not remembered: it raises again next time.

Mutating a frozen object behind its back (``object.__setattr__``) is not
seen: build a new object (``dataclasses.replace``) instead.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Any, Callable, Hashable

import jax
import numpy as np

# keys remembered per pair, most recent kept (e.g. one per agent's parameters)
KEYS_PER_PAIR = 16


def value_key(tree) -> Hashable | None:
    """A hashable stand-in for the values in ``tree`` (equal only for equal types and bytes), or ``None``."""
    try:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        hash(treedef)  # custom nodes with unhashable aux data: not capturable
    except Exception:  # noqa: BLE001
        return None
    out = [treedef]
    for leaf in leaves:
        if leaf is None or isinstance(leaf, (bool, int, str)):
            out.append((type(leaf), leaf))
        elif isinstance(leaf, float):
            out.append((type(leaf), leaf.hex()))  # -0.0 and 0.0 differ
        elif isinstance(leaf, complex):
            out.append((type(leaf), leaf.real.hex(), leaf.imag.hex()))
        elif isinstance(leaf, (np.ndarray, np.generic, jax.Array)) and not isinstance(leaf, jax.core.Tracer):
            try:
                arr = np.asarray(leaf)
            except Exception:  # noqa: BLE001 - not concrete
                return None
            if arr.dtype.hasobject:
                return None
            out.append((type(leaf), bool(getattr(leaf, "weak_type", False)), arr.dtype.str, arr.shape, arr.tobytes()))
        else:
            return None
    return tuple(out)


class _WeakIdMap:
    """``obj -> value`` by identity, holding ``obj`` weakly; the entry goes when ``obj`` does."""

    def __init__(self):
        self._entries: dict[int, tuple[weakref.ref, Any]] = {}

    def get(self, obj):
        hit = self._entries.get(id(obj))
        if hit is None or hit[0]() is not obj:  # a dead entry whose id was recycled is a miss
            return None
        return hit[1]

    def set(self, obj, value) -> None:
        """Raises ``TypeError`` when ``obj`` cannot be weakly referenced."""
        key, entries = id(obj), self._entries

        def forget(ref, key=key):
            if entries.get(key, (None,))[0] is ref:  # only this entry, never a newer one at the same id
                del entries[key]

        entries[key] = (weakref.ref(obj, forget), value)

    def __len__(self) -> int:
        return len(self._entries)


class PassedChecks:
    """Which checks ``(a, b, key)`` have passed, while ``a`` and ``b`` live. See the module docstring."""

    def __init__(self, keys_per_pair: int = KEYS_PER_PAIR):
        self._by_a = _WeakIdMap()  # a -> _WeakIdMap(b -> OrderedDict(key -> None))
        self._keys_per_pair = int(keys_per_pair)

    def passed(self, a, b, key) -> bool:
        if key is None:
            return False
        by_b = self._by_a.get(a)
        keys = None if by_b is None else by_b.get(b)
        if keys is None or key not in keys:
            return False
        keys.move_to_end(key)
        return True

    def remember(self, a, b, key) -> None:
        if key is None:
            return
        try:
            by_b = self._by_a.get(a)
            if by_b is None:
                by_b = _WeakIdMap()
                self._by_a.set(a, by_b)
            keys = by_b.get(b)
            if keys is None:
                keys = OrderedDict()
                by_b.set(b, keys)
        except TypeError:  # not weakly referenceable: nothing is remembered for it
            return
        keys[key] = None
        keys.move_to_end(key)
        while len(keys) > self._keys_per_pair:
            keys.popitem(last=False)

    def run(self, a, b, key, check: Callable[[], Any]) -> None:
        """``check()`` unless it passed before for ``(a, b, key)``; a pass (no exception) is remembered."""
        if self.passed(a, b, key):
            return
        check()
        self.remember(a, b, key)

    def pairs(self) -> int:
        """How many ``a`` objects have remembered passes (for tests)."""
        return len(self._by_a)
