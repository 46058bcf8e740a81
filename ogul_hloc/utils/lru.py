"""An LRU mapping bounded in entries and in bytes (the feature and image-evidence caches)."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np


def nbytes(value: Any) -> int:
    """Bytes held by a cached value: arrays (or objects with ``nbytes``), in dicts and tuples."""
    if isinstance(value, np.ndarray) or hasattr(value, "nbytes"):
        return int(value.nbytes)
    if isinstance(value, dict):
        return sum(nbytes(v) for v in value.values())
    if isinstance(value, (tuple, list)):
        return sum(nbytes(v) for v in value)
    return 0


class ByteLRU:
    """An LRU mapping bounded by its number of entries and by the bytes of their arrays.

    A value larger than ``max_bytes`` on its own is not kept.
    """

    def __init__(self, size: int, max_bytes: int | None):
        self.size, self.max_bytes = size, max_bytes
        self.data: OrderedDict[Any, Any] = OrderedDict()
        self.sizes: dict[Any, int] = {}
        self.nbytes = 0

    def __contains__(self, key: Any) -> bool:
        return key in self.data

    def __len__(self) -> int:
        return len(self.data)

    def clear(self) -> None:
        """Forget every entry."""
        self.data.clear()
        self.sizes.clear()
        self.nbytes = 0

    def get(self, key: Any) -> Any:
        """The value of key (now the most recently used)."""
        self.data.move_to_end(key)
        return self.data[key]

    def put(self, key: Any, value: Any) -> None:
        """Insert value, then drop the least recently used entries beyond the bounds."""
        n = nbytes(value)
        if self.max_bytes is not None and n > self.max_bytes:
            return
        if key in self.data:
            self.nbytes -= self.sizes[key]
        self.data[key], self.sizes[key] = value, n
        self.data.move_to_end(key)
        self.nbytes += n
        while len(self.data) > self.size or (
            self.max_bytes is not None and self.nbytes > self.max_bytes
        ):
            old, _ = self.data.popitem(last=False)
            self.nbytes -= self.sizes.pop(old)
