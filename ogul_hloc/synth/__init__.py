"""Deterministic synthetic day/night city with exact ground truth (demo and test data)."""

from .city import CITY_CONFS, default_conf, generate_city, large_conf, tiny_conf
from .loader import City

__all__ = ["CITY_CONFS", "City", "default_conf", "generate_city", "large_conf", "tiny_conf"]
