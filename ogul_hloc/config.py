"""Pipeline configs: YAML/JSON presets in confs/, loadable by name, resolved to stage confs."""

from __future__ import annotations

import json
from copy import deepcopy
from pathlib import Path
from typing import Any

import yaml

from .utils.base_model import merge_confs

CONF_DIR = Path(__file__).parent / "confs"  # the top-level confs/ (a link), packaged in wheels


def available_confs() -> list[str]:
    """Names of the presets in confs/."""
    if not CONF_DIR.is_dir():
        return []
    return sorted(p.stem for p in CONF_DIR.glob("*.y*ml")) + sorted(
        p.stem for p in CONF_DIR.glob("*.json")
    )


def load_conf(name_or_path: str | Path) -> dict[str, Any]:
    """A pipeline config from a preset name (confs/NAME.yaml) or a YAML/JSON file path."""
    path = Path(name_or_path)
    if not path.exists():
        for ext in (".yaml", ".yml", ".json"):
            cand = CONF_DIR / f"{name_or_path}{ext}"
            if cand.exists():
                path = cand
                break
        else:
            raise FileNotFoundError(
                f"No config '{name_or_path}' (not a file, not in {CONF_DIR}: {available_confs()})"
            )
    text = path.read_text()
    conf = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    if not isinstance(conf, dict):
        raise ValueError(f"Config {path} must be a mapping")
    base = conf.pop("base", None)
    if base:
        conf = merge_confs(load_conf(base), conf)
    return conf


def resolve_stage_conf(
    value: str | dict | None, presets: dict[str, dict], what: str
) -> dict | None:
    """A stage conf from a preset name, a dict {'name': preset, ...overrides}, or a full dict."""
    if value is None:
        return None
    if isinstance(value, str):
        if value not in presets:
            raise KeyError(f"Unknown {what} preset '{value}'; choose from {sorted(presets)}")
        return deepcopy(presets[value])
    if isinstance(value, dict):
        value = deepcopy(value)
        preset = value.pop("preset", None)
        if preset is not None:
            if preset not in presets:
                raise KeyError(f"Unknown {what} preset '{preset}'; choose from {sorted(presets)}")
            return merge_confs(presets[preset], value)
        return value
    raise TypeError(f"{what} conf must be a preset name or a dict, got {type(value)}")
