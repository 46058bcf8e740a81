"""Object classes of the box detector and the object store (a box's ``box_class`` indexes these)."""

from __future__ import annotations

__all__ = ["BOX_CLASSES", "WINDOW", "class_index"]

# stored as int8 ``box_class``; a store without the field holds windows only
BOX_CLASSES: tuple[str, ...] = ("window", "door", "sign", "arch")
WINDOW = 0


def class_index(name: str) -> int:
    """Index of a class name in BOX_CLASSES (ValueError naming the known classes)."""
    try:
        return BOX_CLASSES.index(name)
    except ValueError:
        known = ", ".join(BOX_CLASSES)
        raise ValueError(f"unknown object class {name!r}; known: {known}") from None
