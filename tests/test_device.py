"""The ``device`` setting of the torch models and similarities: CUDA when torch sees a GPU (as
hloc), else the CPU; it reaches every model; ``device="cpu"`` and the default give the same
outputs here; where a model runs is not part of any store fingerprint."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from ogul_hloc import detect_objects, extract_features
from ogul_hloc.detection.detector import load_window_detector
from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul.guided import similarity_matrix
from ogul_hloc.synth.corner import render_corner
from ogul_hloc.synth.facade_pair import make_facade_pair
from ogul_hloc.utils.device import default_device, resolve_device
from ogul_hloc.utils.nn import nn_match


def test_default_is_cuda_when_torch_sees_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert default_device() == "cuda" and resolve_device(None) == torch.device("cuda")
    assert NearestNeighbor().device.type == "cuda"  # resolved at build time, nothing moved
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert default_device() == "cpu" and NearestNeighbor().device.type == "cpu"


def test_bad_or_missing_devices_are_clear_errors(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="Unknown device"):
        resolve_device("gpu0")
    with pytest.raises(ValueError, match="no CUDA GPU"):
        NearestNeighbor({"device": "cuda"})


def _pair_data(seed: int = 1) -> dict:
    s = make_facade_pair(seed, n_points=800, n_clutter=200)
    data = {"name0": "a.png", "name1": "b.png"}
    for i in (0, 1):
        data[f"keypoints{i}"] = torch.from_numpy(s[f"kp{i}"]).float()[None]
        data[f"descriptors{i}"] = torch.from_numpy(s[f"desc{i}"]).float()[None]
        data[f"objects{i}"] = s[f"objects{i}"]
    return data


def test_matchers_give_the_same_matches_on_cpu_and_by_default():
    data = _pair_data()
    for cls, conf in ((NearestNeighbor, {}), (OGuL, {"verify": False})):
        default = cls(conf)(data)
        cpu = cls({**conf, "device": "cpu"})(data)
        assert torch.equal(default["matches0"], cpu["matches0"])
        assert torch.equal(default["matching_scores0"], cpu["matching_scores0"])
        assert (default["matches0"] >= 0).sum() > 100  # real matches compared
    d0, d1 = data["descriptors0"][0], data["descriptors1"][0]
    m, s = nn_match(d0, d1, device="cpu")
    assert m.device.type == "cpu" and torch.equal(m, NearestNeighbor()(data)["matches0"][0])
    assert torch.equal(similarity_matrix(d0, d1, "cpu"), similarity_matrix(d0, d1))


def test_window_detector_and_object_stage_take_the_device():
    det = load_window_detector(device="cpu")
    assert det.device == torch.device("cpu")
    assert {p.device.type for p in det.model.parameters()} == {"cpu"}
    conf = copy.deepcopy(detect_objects.confs["windownet-raw"])
    pipe = detect_objects.ObjectPipeline({**conf, "device": "cpu"})
    assert pipe.detector.device == torch.device("cpu")
    # the device is not among the settings the store records (its fingerprint)
    assert pipe.attrs() == detect_objects.ObjectPipeline(conf).attrs()
    gray = render_corner(width=320, height=240, focal=250.0).image
    image = np.repeat(gray[..., None], 3, -1) if gray.ndim == 2 else gray
    a, b = pipe.process(image), detect_objects.ObjectPipeline(conf).process(image)
    assert len(a["boxes"]) >= 5 and all(np.array_equal(a[k], b[k]) for k in a)


def test_extractor_device_is_not_in_the_features_fingerprint():
    conf = copy.deepcopy(extract_features.confs["aliked-n16"])
    base = extract_features.features_fingerprint(conf, True)
    conf["model"]["device"] = "cuda"
    assert extract_features.features_fingerprint(conf, True) == base
    assert "device" not in str(base)


@pytest.mark.shared
def test_aliked_extractor_and_backbone_run_on_the_device(shared):
    from ogul_hloc.detection.descriptors import AlikedBackbone
    from ogul_hloc.extractors.aliked import ALIKEDExtractor

    weights = shared("weights", "aliked")
    image = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(0))
    outs = []
    for device in ("cpu", None):
        model = ALIKEDExtractor({"weights": str(weights), "device": device})
        assert model.device.type == (default_device() if device is None else "cpu")
        assert {p.device.type for p in model.parameters()} == {model.device.type}
        outs.append(model({"image": image}))
    assert all(torch.equal(outs[0][k].cpu(), outs[1][k].cpu()) for k in outs[0])
    bb = AlikedBackbone(weights=weights / "aliked-n16.pth", device="cpu")
    assert {p.device.type for p in bb.net.parameters()} == {"cpu"}
    dense = bb((image[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8))
    assert dense.device.type == "cpu" and dense.shape[1] == bb.dim


def test_ogul_top2_lists_are_made_once_where_the_similarity_is():
    """OGuL's full top-2 lists come from the similarity's own tensor (a GPU's, on a GPU), once
    per pair, as host tensors equal to ``topk_rows_cols`` of the host copy."""
    from ogul_hloc.ogul.match import TopK
    from ogul_hloc.utils.nn import topk_rows_cols

    g = torch.Generator().manual_seed(0)
    sim = torch.rand(40, 30, generator=g)
    top = TopK(sim)
    first = top()
    assert top.sim is None  # the device tensor is let go once the lists exist
    assert top() is first  # made once
    for got, want in zip(first, topk_rows_cols(sim, 2)):
        assert got.device.type == "cpu" and torch.equal(got, want)
