"""Base class of extractors and matchers, shaped like hloc's BaseModel."""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from copy import deepcopy
from typing import Any

import torch
from torch import nn


def merge_confs(default: dict, conf: dict | None) -> dict:
    """Recursively merge a user conf into a default conf (user values win)."""
    out = deepcopy(default)
    for k, v in (conf or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_confs(out[k], v)
        else:
            out[k] = deepcopy(v)
    return out


class BaseModel(nn.Module, metaclass=ABCMeta):
    """A model with a default conf, declared inputs and a forward on a data dict."""

    default_conf: dict[str, Any] = {}
    required_inputs: list[str] = []

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = merge_confs(self.default_conf, conf)
        self._init(self.conf)
        for p in self.parameters():
            p.requires_grad = False

    def forward(self, data: dict) -> dict:
        """Check the declared inputs are present, then run the model."""
        missing = [k for k in self.required_inputs if k not in data]
        if missing:
            raise KeyError(f"{type(self).__name__} is missing inputs: {missing}")
        with torch.no_grad():
            return self._forward(data)

    @abstractmethod
    def _init(self, conf: dict) -> None:
        """Build the model from its conf."""

    @abstractmethod
    def _forward(self, data: dict) -> dict:
        """Run the model on a data dict."""


def dynamic_load(package: str, name: str) -> type[BaseModel]:
    """Import ``package.name`` and return the BaseModel subclass defined there."""
    import importlib
    import inspect

    try:
        module = importlib.import_module(f"{package}.{name}")
    except ModuleNotFoundError as e:
        raise ValueError(f"Unknown model '{name}' in {package}") from e
    classes = [
        c
        for _, c in inspect.getmembers(module, inspect.isclass)
        if issubclass(c, BaseModel) and c is not BaseModel and c.__module__ == module.__name__
    ]
    if not classes:
        raise ValueError(f"No model class found in {package}.{name}")
    return classes[0]
