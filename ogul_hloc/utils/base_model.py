"""Base class of extractors and matchers, shaped like hloc's BaseModel."""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from copy import deepcopy
from pathlib import Path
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
    # keys of the data dict the forward reads (hloc's attribute; a missing one is an error)
    required_inputs: list[str] = []
    # stores the stages feed a matcher through conf keys of the same name: "objects" (an object
    # store path: the pipeline runs the object stage) and "images" (the image root)
    store_inputs: tuple[str, ...] = ()

    @classmethod
    def resolve_weights(cls, conf: dict, weights_dir: str | Path) -> dict:
        """The model conf (without "name") with its weights pointed into weights_dir."""
        return conf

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
    """The BaseModel subclass of ``package.name``, or of a dotted import path given as name.

    A name without a dot is a module of ``package`` (its one BaseModel subclass); a dotted name
    is a module of its own (``tests.toy_matchers``) or a class in one (``pkg.mod.Class``).
    """
    import importlib
    import inspect

    if "." not in name:
        module_name, attr = f"{package}.{name}", None
    else:
        module_name, attr = name, None
        try:
            importlib.import_module(module_name)
        except ModuleNotFoundError:  # pkg.mod.Class (or unknown: the import below says so)
            module_name, attr = name.rsplit(".", 1)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ValueError(f"Unknown model '{name}' (no module {module_name}) in {package}") from e
    if attr is not None:
        cls = getattr(module, attr, None)
        if not (inspect.isclass(cls) and issubclass(cls, BaseModel)):
            raise ValueError(f"{module_name} defines no model class {attr!r} (model '{name}')")
        return cls
    classes = [
        c
        for _, c in inspect.getmembers(module, inspect.isclass)
        if issubclass(c, BaseModel) and c is not BaseModel and c.__module__ == module.__name__
    ]
    if not classes:
        raise ValueError(f"No model class found in {module_name}")
    return classes[0]
