"""The one table of presets, and pipeline configs loaded from preset names or files.

Every preset lives in a YAML file of ``ogul_hloc/presets/``, one file per kind:

- ``features.yaml``: extractor presets (``extract_features.confs``);
- ``matchers.yaml``: matcher presets (``match_features.confs``);
- ``objects.yaml``: object-store presets (``detect_objects.confs``);
- ``pipelines.yaml``: pipeline presets (``ogul run --conf NAME``, ``pipeline.run(NAME)``, the
  demo's and the benchmarks' methods, ``methods.METHODS``) and ``default``, the conf every
  pipeline conf is merged over (``pipeline.default_pipeline_conf``).

Each file maps a name to a preset; a preset with ``base: OTHER`` is OTHER (of the same file)
deep-merged with the preset's own keys. ``presets(kind)`` is the resolved table, and the
per-module ``confs`` dicts are that same dict object, not copies. Pipeline presets are named
``FEATURES+MATCHER[-VARIANT]`` (``sift+ogul``, ``sift+ogul-s1``); ``sift-ogul`` is accepted
as an alias (``canonical_name``). A pipeline conf file (YAML/JSON) may name a pipeline preset
or another file (relative to its folder) as its ``base:``.
"""

from __future__ import annotations

import json
from copy import deepcopy
from pathlib import Path
from typing import Any

import yaml

from .utils.base_model import merge_confs

PRESET_DIR = Path(__file__).parent / "presets"  # package data (pyproject.toml)
KINDS = ("features", "matchers", "objects", "pipelines")
OBJECTS = "<objects>"  # in a pipeline preset: the caller's object preset
DEFAULT_OBJECTS = "windownet-aliked"  # what "<objects>" becomes where no caller names one
_TABLES: dict[str, dict[str, dict[str, Any]]] = {}


class PresetError(KeyError, ValueError):
    """A bad preset table, an unknown preset name or base (a user error: one line, exit 2)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class _UniqueKeyLoader(yaml.SafeLoader):
    """A YAML loader that refuses a mapping with the same key twice (a preset named twice)."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    """A mapping node as a dict; a repeated key is an error naming its line."""
    keys = [loader.construct_object(k, deep=True) for k, _ in node.value]
    seen = set()
    for key, (knode, _) in zip(keys, node.value):
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} given twice (line {knode.start_mark.line + 1})"
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def read_yaml(path: Path) -> Any:
    """A YAML or JSON file's content; a syntax error or a repeated key names the file."""
    text = Path(path).read_text()
    try:
        if Path(path).suffix == ".json":
            return json.loads(text)
        return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
    except (yaml.YAMLError, json.JSONDecodeError) as e:
        raise PresetError(f"{path}: not a valid conf file ({' '.join(str(e).split())})") from e


def resolve_bases(raw: dict[str, Any], path: Path) -> dict[str, dict[str, Any]]:
    """Every preset of a table with its ``base:`` chain merged in (unknown bases and cycles
    are errors naming the file)."""
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise PresetError(f"{path}: a preset table maps names to mappings")
    done: dict[str, dict[str, Any]] = {}

    def resolve(name: str, chain: tuple[str, ...]) -> dict[str, Any]:
        if name in done:
            return done[name]
        if name in chain:
            raise PresetError(f"{path}: the bases of {' -> '.join([*chain, name])} form a cycle")
        own = deepcopy(raw[name])
        base = own.pop("base", None)
        if base is not None:
            if base not in raw:
                raise PresetError(f"{path}: preset '{name}' has an unknown base '{base}'")
            own = merge_confs(resolve(base, (*chain, name)), own)
        done[name] = own
        return own

    return {name: resolve(name, ()) for name in raw}


def load_table(path: Path) -> dict[str, dict[str, Any]]:
    """A preset table file (name -> preset), every ``base:`` merged in."""
    return resolve_bases(read_yaml(path), path)


def presets(kind: str) -> dict[str, dict[str, Any]]:
    """The resolved table of a kind (features, matchers, objects, pipelines); always the same
    dict object, which the modules' ``confs`` dicts are."""
    if kind not in KINDS:
        raise PresetError(f"Unknown kind of preset '{kind}'; choose from {list(KINDS)}")
    if kind not in _TABLES:
        _TABLES[kind] = load_table(PRESET_DIR / f"{kind}.yaml")
    return _TABLES[kind]


def canonical_name(name: str) -> str:
    """The pipeline preset a name means: itself, or for ``sift-ogul``-style aliases the
    ``sift+ogul`` preset (the first '-' read as the '+')."""
    table = presets("pipelines")
    if name not in table and "+" not in name and name.replace("-", "+", 1) in table:
        return name.replace("-", "+", 1)
    return name


def pipeline_names() -> list[str]:
    """The pipeline presets' names (``default`` aside)."""
    return [n for n in presets("pipelines") if n != "default"]


def available_confs() -> list[str]:
    """Names of the pipeline presets (``--conf NAME``)."""
    return pipeline_names()


def pipeline_preset(name: str) -> dict[str, Any]:
    """A pipeline preset (alias accepted) as stored: ``<objects>`` left for the caller."""
    table = presets("pipelines")
    canonical = canonical_name(name)
    if canonical not in table:
        raise PresetError(f"Unknown pipeline preset '{name}'; choose from {pipeline_names()}")
    return deepcopy(table[canonical])


def fill_objects(conf: dict[str, Any], objects: str) -> dict[str, Any]:
    """A pipeline conf with every ``<objects>`` in its ``objects`` entry replaced by the
    object preset ``objects`` (in place; returned)."""

    def fill(value: Any) -> Any:
        if isinstance(value, str):
            return value.replace(OBJECTS, objects)
        if isinstance(value, dict):
            return {k: fill(v) for k, v in value.items()}
        if isinstance(value, list):
            return [fill(v) for v in value]
        return value

    if "objects" in conf:
        conf["objects"] = fill(conf["objects"])
    return conf


def _load_file(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """A pipeline conf file with its ``base:`` (a preset name or a file) merged in."""
    key = path.resolve()
    if key in chain:
        names = " -> ".join(str(p) for p in (*chain, key))
        raise PresetError(f"{path}: the bases of {names} form a cycle")
    conf = read_yaml(path)
    if not isinstance(conf, dict):
        raise PresetError(f"{path}: a conf file must be a mapping")
    base = conf.pop("base", None)
    if base is None:
        return conf
    if not isinstance(base, str):
        raise PresetError(f"{path}: base must be a preset name or a file, got {base!r}")
    local = path.parent / base
    if not local.is_file():
        local = Path(base)  # relative to the working folder, as before
    if local.is_file():
        parent = _load_file(local, (*chain, key))
    elif canonical_name(base) in presets("pipelines"):
        parent = pipeline_preset(base)
    else:
        raise PresetError(
            f"{path}: unknown base '{base}' (not a file, not a pipeline preset: {pipeline_names()})"
        )
    return merge_confs(parent, conf)


def load_conf(name_or_path: str | Path) -> dict[str, Any]:
    """A pipeline config from a preset name (alias accepted) or a YAML/JSON file path (its
    ``base:`` merged in); ``<objects>`` becomes the default object preset."""
    path = Path(name_or_path)
    if path.is_file():
        conf = _load_file(path, ())
    elif canonical_name(str(name_or_path)) in presets("pipelines"):
        conf = pipeline_preset(str(name_or_path))
    else:
        raise FileNotFoundError(
            f"No config '{name_or_path}' (not a file, not a pipeline preset: {pipeline_names()})"
        )
    return fill_objects(conf, DEFAULT_OBJECTS)


def resolve_stage_conf(
    value: str | dict | None, presets: dict[str, dict], what: str
) -> dict | None:
    """A stage conf from a preset name, a dict {'preset': NAME, ...overrides}, or a full dict."""
    if value is None:
        return None
    if isinstance(value, str):
        if value not in presets:
            raise PresetError(f"Unknown {what} preset '{value}'; choose from {sorted(presets)}")
        return deepcopy(presets[value])
    if isinstance(value, dict):
        value = deepcopy(value)
        preset = value.pop("preset", None)
        if preset is not None:
            if preset not in presets:
                raise PresetError(
                    f"Unknown {what} preset '{preset}'; choose from {sorted(presets)}"
                )
            return merge_confs(presets[preset], value)
        return value
    raise TypeError(f"{what} conf must be a preset name or a dict, got {type(value)}")
