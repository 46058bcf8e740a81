"""Named methods, one table for the demo and the WxBS benchmark: the pipeline presets.

A method is a pipeline preset of ``ogul_hloc/presets/pipelines.yaml`` (``config``): a dict of
``pipeline.run`` keys, ``features`` and ``matcher`` (preset names or
``{"preset": NAME, ...overrides}``) and, for OGuL, ``objects``. OGuL methods leave the object
preset to the caller (``"<objects>"``, filled by ``method_conf(name, objects=...)``): the demo
uses weight-free box descriptors (``windownet-raw``), the WxBS benchmark ALIKED GeM
(``windownet-aliked``).
"""

from __future__ import annotations

from typing import Any

from .config import OBJECTS, fill_objects, pipeline_names, pipeline_preset, presets

BASE_OBJECTS = OBJECTS  # placeholder for the caller's object preset

# name -> preset as stored ("<objects>" unfilled): the pipeline table's entries, not copies
METHODS: dict[str, dict[str, Any]] = {n: presets("pipelines")[n] for n in pipeline_names()}


def method_conf(name: str, objects: str = "windownet-aliked") -> dict[str, Any]:
    """The pipeline conf of a named method, with ``objects`` as the OGuL object preset."""
    try:
        conf = pipeline_preset(name)
    except KeyError:
        raise KeyError(f"Unknown method '{name}'; choose from {sorted(METHODS)}") from None
    return fill_objects(conf, objects)
