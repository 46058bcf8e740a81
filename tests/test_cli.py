"""The command line a newcomer meets: ``ogul --help`` describes every command; missing weights
end in one line naming the weights and ``--weights-dir``, exit status 2, before any heavy stage;
``--weights`` is a hidden alias; the WxBS JSON keeps the methods finished before a failure.

Missing weights are simulated offline-proof: an empty ``--weights-dir`` and ``$OGUL_WEIGHTS_DIR``
pointing at an empty folder, so no download is ever tried.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ogul_hloc import cli
from ogul_hloc.benchmarks import wxbs

from .conftest import run_ogul

ROOT = Path(__file__).resolve().parents[1]


def ogul(*args: str, env: dict[str, str] | None = None, timeout: float = 120):
    """Run ``python -m ogul_hloc.cli ARGS`` on this checkout; the completed process."""
    return run_ogul(*args, cwd=ROOT, env=env, timeout=timeout)


def _texture(seed: int, size: tuple[int, int] = (160, 200)) -> np.ndarray:
    """A blurred-noise grey texture (uint8 RGB) that SIFT finds keypoints on."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size[0] // 8, size[1] // 8), dtype=np.uint8)
    big = np.asarray(Image.fromarray(small).resize(size[::-1], Image.BICUBIC))
    return np.repeat(big[..., None], 3, 2)


@pytest.fixture
def photos(tmp_path) -> Path:
    """Two small textured photos in a folder."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(_texture(i)).save(folder / f"{i}.jpg")
    return folder


@pytest.fixture
def no_weights(tmp_path) -> tuple[Path, dict[str, str]]:
    """An empty weights folder and an environment whose $OGUL_WEIGHTS_DIR is empty too."""
    empty = tmp_path / "no-weights"
    empty.mkdir()
    env_dir = tmp_path / "env-weights"
    env_dir.mkdir()
    return empty, {"OGUL_WEIGHTS_DIR": str(env_dir)}


@pytest.fixture
def wxbs_root(tmp_path) -> Path:
    """A one-pair WxBS layout: a texture and its 7-px shift, with exact GT correspondences."""
    scene = tmp_path / "wxbs" / "WGBS" / "shift"
    scene.mkdir(parents=True)
    img = _texture(3, (200, 260))
    Image.fromarray(img[:, :240]).save(scene / "01.png")
    Image.fromarray(img[:, 7:247]).save(scene / "02.png")
    xy = np.stack(np.meshgrid(np.arange(20, 220, 20), np.arange(20, 180, 20)), -1).reshape(-1, 2)
    np.savetxt(scene / "corrs.txt", np.concatenate([xy, xy - [7, 0]], 1))
    return tmp_path / "wxbs"


def assert_weights_error(proc, flag: str = "--weights-dir") -> str:
    """Exit status 2 and a single stderr line naming the ALIKED weights file and the flag."""
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr
    assert "error:" in lines[-1] and "aliked-n16.pth" in lines[-1] and flag in lines[-1]
    assert sum("error" in line for line in lines) == 1
    return lines[-1]


def test_help_lists_every_command_with_a_description():
    """`ogul --help`, as a shell runs it."""
    proc = ogul("--help")
    assert proc.returncode == 0
    listed = {
        line.split()[0]: line.split(None, 1)[1]
        for line in proc.stdout.splitlines()[1:]
        if line.startswith("  ")
    }
    commands = ["demo", "run", "generate-city", *cli.STAGES, "benchmark"]
    assert sorted(listed) == sorted(commands)
    assert all(len(text.split()) >= 3 for text in listed.values())


def test_the_command_line_starts_without_torch():
    """`ogul --help`, pairs-poses and evaluate stay fast: the CLI module imports no torch."""
    code = "import sys, ogul_hloc.cli; sys.exit('torch' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=60).returncode == 0


def test_benchmark_help_and_unknown_command(capsys):
    assert cli.main(["benchmark", "--help"]) == 0
    text = capsys.readouterr().out
    assert all(f"  {name} " in text for name in cli.BENCHMARKS)
    assert cli.main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


def _help(capsys, *argv: str) -> str:
    """The --help text of a command, in-process (argparse exits 0 after printing it)."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*argv, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_weights_dir_is_the_one_spelling_and_weights_a_hidden_alias(capsys):
    commands = [["extract"], ["detect"], ["run"], ["reconstruct"], ["demo"]]
    for argv in [*commands, ["benchmark", "wxbs"], ["benchmark", "object-speed"]]:
        text = _help(capsys, *argv)
        assert "--weights-dir" in text, argv
        assert "--weights " not in text and "--weights\n" not in text, argv


def test_detect_without_weights_is_a_one_line_error(photos, no_weights, tmp_path, capsys):
    empty, env = no_weights
    out = tmp_path / "o.h5"
    # no flag at all: $OGUL_WEIGHTS_DIR is where the weights are looked for
    line = assert_weights_error(ogul("detect", "--images", str(photos), "--out", str(out), env=env))
    assert env["OGUL_WEIGHTS_DIR"] in line
    # --weights-dir, and the old spelling --weights (hidden from --help), name the file in DIR
    for flag in ("--weights-dir", "--weights"):
        argv = ["detect", "--images", str(photos), "--out", str(out), flag, str(empty)]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(empty / "aliked" / "aliked-n16.pth") in err[0]
        assert "--weights-dir" in err[0]
    assert not out.exists()


def test_run_fails_on_weights_before_any_stage(photos, no_weights, tmp_path):
    empty, env = no_weights
    outputs = tmp_path / "outputs"
    args = ["--conf", "sift-ogul", "--images", str(photos), "--queries", str(photos)]
    proc = ogul("run", *args, "--outputs", str(outputs), "--weights-dir", str(empty), env=env)
    assert_weights_error(proc)
    # nothing was extracted, matched or reconstructed
    assert not outputs.exists() or not any(outputs.rglob("*.h5"))
    assert not outputs.exists() or not any(outputs.rglob("*.bin"))


def test_demo_checks_every_methods_weights_before_the_city(no_weights, tmp_path):
    empty, env = no_weights
    methods = "sift+nn-mutual,aliked+nn-mutual"
    out = tmp_path / "demo"
    argv = ["--city", "tiny", "--out", str(out), "--methods", methods, "--weights-dir", str(empty)]
    assert_weights_error(ogul("demo", *argv, env=env))
    assert not (out / "city").exists()  # not even the city was generated


def test_wxbs_checks_every_methods_weights_before_the_first(wxbs_root, no_weights, tmp_path):
    empty, env = no_weights
    out = tmp_path / "res" / "wxbs.json"
    methods = "sift+nn-mutual,sift+ogul"
    args = ["--root", str(wxbs_root), "--out", str(out), "--methods", methods]
    proc = ogul("benchmark", "wxbs", *args, "--weights-dir", str(empty), env=env)
    assert_weights_error(proc)
    assert not out.exists()
    assert not any((tmp_path / "res").rglob("*.h5"))  # not even SIFT ran


def test_wxbs_json_keeps_the_methods_finished_before_a_failure(wxbs_root, tmp_path, monkeypatch):
    real = wxbs.run_method

    def failing_second(method, *args, **kwargs):
        if method == "sift+nn-ratio":
            raise OSError("simulated failure of the second method")
        return real(method, *args, **kwargs)

    monkeypatch.setattr(wxbs, "run_method", failing_second)
    out = tmp_path / "wxbs.json"
    methods = "sift+nn-mutual,sift+nn-ratio"
    argv = ["--root", str(wxbs_root), "--out", str(out), "--methods", methods]
    assert cli.main(["benchmark", "wxbs", *argv]) == 2
    result = json.loads(out.read_text())
    assert list(result["methods"]) == ["sift+nn-mutual"]
    pair = result["methods"]["sift+nn-mutual"]["pairs"]["WGBS/shift"]
    assert pair["num_matches"] > 20
    assert pair["recall"][5] > 0.9  # a pure shift: F from SIFT's matches explains the GT
