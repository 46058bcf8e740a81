"""The stores of one run, built in one order: features, objects when the run has an object
stage (a matcher whose ``store_inputs`` hold "objects" requires one), then the matches of
each pairs file. ``pipeline.run``, ``pipeline.run_photos``, ``reconstruction.run_from_images``,
the demo (through ``pipeline.run``) and the WxBS / homography benchmarks all build their stores
with a ``Stages``; each pairs, reconstructs or localizes as it needs in between.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from . import detect_objects, extract_features, match_features

# object preset of a run whose matcher reads objects and whose conf names none
DEFAULT_OBJECTS = "windownet-aliked"


def store_inputs(matcher_conf: dict) -> tuple[str, ...]:
    """The stores a matcher conf's class reads besides the features ("objects", "images")."""
    return tuple(match_features.matcher_class(matcher_conf).store_inputs)


def needs_objects(matcher_conf: dict) -> bool:
    """Whether the matcher of a conf reads an object store (the run needs an object stage)."""
    return "objects" in store_inputs(matcher_conf)


def feed_matcher(matcher_conf: dict, objects: Path | None, images: Path | None) -> dict:
    """Set the stores a matcher reads in its model conf: the run's object store (matches then
    depend on its boxes, whatever the matcher) and, when the matcher reads images, the image
    root unless its conf names one."""
    model = matcher_conf["model"]
    if objects is not None:
        model["objects"] = str(objects)
    if images is not None and "images" in store_inputs(matcher_conf):
        model.setdefault("images", str(images))
    return matcher_conf


class Stages:
    """Features, objects and matches of one run under ``outputs``, with each stage's time.

    Store names are those every entry point used: ``{features output}.h5``,
    ``{objects output}.h5`` and ``{tag}_{suffix}.h5`` with tag
    ``{features output}_{matcher output}[_{objects output}]``. The matcher conf is fed in
    place (``feed_matcher``) once the objects exist.
    """

    def __init__(
        self,
        features_conf: dict,
        matcher_conf: dict,
        objects_conf: dict | None,
        images: str | Path,
        outputs: str | Path,
        verbose: bool = False,
        overwrite: bool = False,
        ray: dict | None = None,
    ):
        if objects_conf is None and needs_objects(matcher_conf):
            raise ValueError(
                f"The matcher '{matcher_conf['model']['name']}' reads objects: give an object "
                "preset (conf 'objects')"
            )
        self.features_conf, self.matcher_conf = features_conf, matcher_conf
        self.objects_conf = objects_conf
        self.images, self.outputs = Path(images), Path(outputs)
        self.verbose, self.overwrite, self.ray = verbose, overwrite, dict(ray or {})
        self.features: Path | None = None
        self.objects: Path | None = None
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time a stage (``timings[name]``, seconds)."""
        t = time.time()
        yield
        self.timings[name] = time.time() - t

    @property
    def tag(self) -> str:
        """The matches' name stem: features, matcher and (with an object stage) objects."""
        tag = f"{self.features_conf['output']}_{self.matcher_conf['output']}"
        if self.objects_conf is not None:  # matches depend on the boxes too
            tag += f"_{self.objects_conf.get('output', 'objects')}"
        return tag

    def prepare(self, names: list[str]) -> Stages:
        """Features of ``names``, then their objects when the run has an object stage."""
        with self.stage("extract"):
            self.features = extract_features.main(
                self.features_conf,
                self.images,
                image_list=names,
                feature_path=self.outputs / f"{self.features_conf['output']}.h5",
                overwrite=self.overwrite,
                verbose=self.verbose,
                **self.ray,
            )
        if self.objects_conf is not None:
            out = self.outputs / f"{self.objects_conf.get('output', 'objects')}.h5"
            with self.stage("objects"):
                self.objects = detect_objects.main(
                    self.objects_conf,
                    self.images,
                    image_list=names,
                    objects_path=out,
                    overwrite=self.overwrite,
                    **self.ray,
                )
        feed_matcher(self.matcher_conf, self.objects, self.images)
        return self

    def match(self, pairs: Path, suffix: str, stage: str | None = None) -> Path:
        """Matches of a pairs file into ``{tag}_{suffix}.h5`` (timed as ``stage`` if given)."""
        if self.features is None:
            raise RuntimeError("Stages.match before Stages.prepare: no features yet")
        with self.stage(stage or f"match_{suffix}"):
            return match_features.main(
                self.matcher_conf,
                pairs,
                self.features,
                matches=self.outputs / f"{self.tag}_{suffix}.h5",
                overwrite=self.overwrite,
                **self.ray,
            )

    def matcher(self) -> Any:
        """The run's matcher, built from its fed conf (to match pairs one by one)."""
        return match_features.build_matcher(self.matcher_conf)
