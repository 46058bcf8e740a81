"""The one table of presets (ogul_hloc/presets/*.yaml): every preset and alias resolves, bases
exist, ablations differ from their base only where they say, the module dicts are the table,
and bad tables and conf files are one-line errors naming the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from ogul_hloc import cli, config, detect_objects, extract_features, match_features, pipeline
from ogul_hloc.config import PresetError, load_conf, presets
from ogul_hloc.methods import METHODS, method_conf

ROOT = Path(__file__).resolve().parents[1]
MODULE_CONFS = {
    "features": extract_features.confs,
    "matchers": match_features.confs,
    "objects": detect_objects.confs,
}


def leaves(d: dict, prefix: tuple = ()) -> dict[tuple, Any]:
    """Path -> value of every leaf of a nested dict (an empty dict is a leaf)."""
    out: dict[tuple, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(leaves(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


def raw_table(kind: str) -> dict[str, dict]:
    """A kind's presets as written (bases not merged)."""
    return config.read_yaml(config.PRESET_DIR / f"{kind}.yaml")


def test_the_module_dicts_are_the_table():
    for kind, confs in MODULE_CONFS.items():
        assert confs is presets(kind), kind
        assert set(confs) == set(raw_table(kind))
    assert pipeline.default_pipeline_conf is presets("pipelines")["default"]
    assert set(METHODS) == set(raw_table("pipelines")) - {"default"}
    # hloc's names and the package's own, each in one kind only
    assert {"NN-mutual", "NN-ratio", "ogul"} <= set(match_features.confs)
    assert {"sift", "aliked-n16"} <= set(extract_features.confs)
    assert {"windownet-aliked", "windownet-raw", "mser-raw"} <= set(detect_objects.confs)
    names = [n for kind in config.KINDS for n in presets(kind)]
    assert len(names) == len(set(names)), "a name in two kinds"


def test_every_stage_preset_resolves_with_its_base():
    package = ROOT / "ogul_hloc"
    for kind, folder in (("features", "extractors"), ("matchers", "matchers")):
        for name, conf in presets(kind).items():
            assert "base" not in conf and conf["output"], (kind, name)
            assert (package / folder / f"{conf['model']['name']}.py").is_file(), (kind, name)
    for name, conf in detect_objects.confs.items():
        assert "base" not in conf and conf["output"], name
        assert conf["detector"]["name"] in ("windownet", "mser"), name
    # a base is merged under the preset: sift-8k is sift with more keypoints
    sift, sift8k = extract_features.confs["sift"], extract_features.confs["sift-8k"]
    assert sift8k["model"] == {**sift["model"], "max_num_features": 8192}
    assert sift8k["preprocessing"] == sift["preprocessing"]


def test_every_pipeline_preset_and_alias_resolves():
    for name in config.pipeline_names():
        alias = name.replace("+", "-", 1)
        assert config.canonical_name(alias) == name
        conf = load_conf(name)
        assert load_conf(alias) == conf
        assert config.OBJECTS not in str(conf)
        full = pipeline.resolve(conf)
        assert full["features"]["output"] and full["matcher"]["model"]["name"], name
        ogul = full["matcher"]["model"]["name"] == "ogul"
        assert (full["objects"] is not None) == ogul, name
        assert set(full) == set(pipeline.default_pipeline_conf)
    assert config.canonical_name("NN-mutual") == "NN-mutual"  # not a pipeline: left alone
    with pytest.raises(FileNotFoundError, match="sift-magic"):
        load_conf("sift-magic")


def _named(path: tuple, override_paths: list[tuple]) -> bool:
    """Whether a leaf path lies on or under (or above) a path the override names."""
    return any(path[: len(o)] == o or o[: len(path)] == path for o in override_paths)


@pytest.mark.parametrize("kind", config.KINDS)
def test_presets_differ_from_their_base_only_in_the_keys_they_name(kind):
    raw, table = raw_table(kind), presets(kind)
    derived = {n: p for n, p in raw.items() if "base" in p}
    assert derived, f"no preset of {kind} uses base:"
    for name, own in derived.items():
        assert own["base"] in raw and own["base"] != name
        named = list(leaves({k: v for k, v in own.items() if k != "base"}))
        mine, base = leaves(table[name]), leaves(table[own["base"]])
        for path in set(mine) | set(base):
            if not _named(path, named):
                assert mine.get(path) == base.get(path), (name, path)
        assert mine != base, f"{name} is its base {own['base']}"


def test_ablations_are_presets_of_the_methods_table():
    """The paper's and the safety ablations are sift+ogul (or aliked+ogul) plus overrides."""
    raw = raw_table("pipelines")
    for name in METHODS:
        if name.startswith(("sift+ogul-", "aliked+ogul-")):
            assert raw[name]["base"] == name.split("-")[0], name
    s1 = method_conf("sift+ogul-s1", "windownet-raw")
    assert s1["matcher"]["model"] == {"nn_below_evidence": True, "fallback_ratio_threshold": 0.8}
    assert s1["objects"] == "windownet-raw"


def test_method_conf_fills_the_callers_object_preset():
    assert method_conf("sift+ogul", "windownet-raw")["objects"] == "windownet-raw"
    assert method_conf("sift+ogul")["objects"] == "windownet-aliked"
    assert method_conf("sift-ogul", "mser-raw") == method_conf("sift+ogul", "mser-raw")
    box = method_conf("sift+ogul-O", "windownet-raw")["objects"]
    assert box == {
        "preset": "windownet-raw",
        "geometry": {"sources": ["O"]},
        "output": "objects-windownet-raw-O",
    }
    # a method with its own object preset keeps it; NN methods have none
    assert method_conf("sift+ogul-mser", "windownet-raw")["objects"] == "mser-raw"
    assert "objects" not in method_conf("sift+nn-ratio", "windownet-raw")
    assert METHODS["sift+ogul"]["objects"] == config.OBJECTS  # the table itself is unfilled


def test_example_confs_base_a_package_preset():
    """confs/ holds examples over package presets, not copies of them."""
    examples = sorted((ROOT / "confs").glob("*.yaml"))
    assert len(examples) >= 2 and (ROOT / "confs" / "README.md").is_file()
    assert not (ROOT / "ogul_hloc" / "confs").exists()
    for path in examples:
        assert config.read_yaml(path)["base"] in config.pipeline_names(), path.name
        full = pipeline.resolve(str(path))
        assert full["features"]["output"], path.name
    photos = load_conf(ROOT / "confs" / "my-photos.yaml")
    assert photos["features"] == "sift-8k" and photos["matcher"] == "ogul"


def test_conf_file_bases_chain_and_merge(tmp_path):
    (tmp_path / "a.yaml").write_text("base: sift+nn-ratio\ntriangulation: {max_error: 2.0}\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("base: ../a.yaml\nname: mine\n")
    conf = load_conf(tmp_path / "sub" / "b.yaml")
    assert conf == {
        "features": "sift",
        "matcher": "NN-ratio",
        "triangulation": {"max_error": 2.0},
        "name": "mine",
    }
    full = pipeline.resolve(conf)
    assert full["triangulation"]["max_error"] == 2.0 and full["localization"]["ransac_thresh"]
    (tmp_path / "c.json").write_text('{"base": "sift-ogul", "objects": "windownet-raw"}')
    assert load_conf(tmp_path / "c.json")["objects"] == "windownet-raw"


def _one_line_error(exc: pytest.ExceptionInfo, *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text and all(w in text for w in words), text
    assert isinstance(exc.value, cli.USER_ERRORS)


def test_bad_bases_are_one_line_errors_naming_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: sift+magic\n")
    with pytest.raises(PresetError) as e:
        load_conf(bad)
    _one_line_error(e, str(bad), "sift+magic")
    bad.write_text(f"base: {bad.name}\n")  # itself
    with pytest.raises(PresetError) as e:
        load_conf(bad)
    _one_line_error(e, str(bad), "cycle")
    table = tmp_path / "t.yaml"
    table.write_text("a: {base: b, x: 1}\nb: {base: a}\nc: {base: nowhere}\n")
    with pytest.raises(PresetError) as e:
        config.load_table(table)
    _one_line_error(e, str(table), "a -> b -> a", "cycle")
    table.write_text("a: {x: 1}\nc: {base: nowhere}\n")
    with pytest.raises(PresetError) as e:
        config.load_table(table)
    _one_line_error(e, str(table), "'c'", "nowhere")
    table.write_text("a: {x: 1, y: {z: 2}}\nc: {base: a, y: {w: 3}}\n")
    assert config.load_table(table)["c"] == {"x": 1, "y": {"z": 2, "w": 3}}


def test_a_bad_conf_file_is_a_one_line_cli_error(tmp_path, capsys):
    bad = tmp_path / "mine.yaml"
    bad.write_text("base: sift+magic\nname: mine\n")
    argv = ["run", "--conf", str(bad), "--dataset", str(tmp_path), "--outputs", str(tmp_path / "o")]
    assert cli.main(argv) == cli.USER_ERROR_STATUS
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "sift+magic" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_name_given_twice_is_an_error(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text("sift: {output: a}\nother: {output: b}\nsift: {output: c}\n")
    with pytest.raises(PresetError) as e:
        config.read_yaml(path)
    _one_line_error(e, str(path), "'sift'", "line 3")


def test_unknown_stage_presets_are_user_errors():
    with pytest.raises(PresetError) as e:
        pipeline.resolve({"features": "sift", "matcher": "NN-magic"})
    _one_line_error(e, "NN-magic", "NN-mutual")
    with pytest.raises(KeyError, match="sift\\+magic"):
        method_conf("sift+magic")
