"""Deterministic synthetic day/night city with exact ground truth (demo and test data)."""

from .city import City, default_conf, generate_city, tiny_conf

__all__ = ["City", "default_conf", "generate_city", "tiny_conf"]
