"""A bounded, thread-safe store of plans by id (least recently used evicted first)."""
from __future__ import annotations

import secrets
import threading
from collections import OrderedDict
from typing import Generic, TypeVar

T = TypeVar("T")


def new_id(prefix: str) -> str:
    """A short random id such as ``plan-3f9c0a1b2d4e``."""
    return f"{prefix}-{secrets.token_hex(6)}"


class LruStore(Generic[T]):
    """At most ``capacity`` entries; :meth:`get` refreshes an entry, :meth:`put` evicts the stalest."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._items: OrderedDict[str, T] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, key: str, value: T) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def get(self, key: str) -> T | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def __contains__(self, key: str) -> bool:
        with self._lock:
            return key in self._items
