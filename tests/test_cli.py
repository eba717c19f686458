"""The `invlight` command on bad input, on Ctrl-C, and fuzzed scene files (issue #7).

Every bad input must end in exit code 2 and exactly one line on stderr, ``error: `` and then
the file, the JSON path or option, and what was wrong: no traceback, and no output file (nor
a temporary one left behind).  The commands run in this process through `invlight.cli.main`
(no interpreter and JAX start-up per case); two tests run real processes.
"""

from __future__ import annotations

import json
import logging
import math
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import OpenEXR
import pytest
import tifffile
from hypothesis import HealthCheck, given, note, settings

import data_synth
import fitters
import fitters._fit
from invlight import InvlightError
from invlight._scene import load_scene
from invlight.cli import main

# --- one small valid image set, copied and broken per case --------------------------------


@pytest.fixture(autouse=True)
def _no_log_warnings(caplog):
    """A library's log warning reaches the user's stderr (logging's last resort) as a second
    line: none may be emitted.  Under pytest they are caught here instead."""
    yield
    records = caplog.get_records("setup") + caplog.get_records("call")
    shown = [r.getMessage() for r in records if r.levelno >= logging.WARNING]
    assert not shown, shown


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("pristine") / "set"
    data_synth.make("directional_emissive", size=(24, 24), views=2, seed=0).write(folder)
    return folder


@pytest.fixture
def image_set(pristine, tmp_path) -> Path:
    folder = tmp_path / "set"
    shutil.copytree(pristine, folder)
    return folder


def _read(folder: Path) -> dict:
    return json.loads((folder / "scene.json").read_text())


def _write(folder: Path, data: dict) -> None:
    (folder / "scene.json").write_text(json.dumps(data, indent=1))


def _edit(folder: Path, change) -> None:
    data = _read(folder)
    change(data)
    _write(folder, data)


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _check_bad_input(capfd, argv, mentions, *, out: Path | None = None) -> str:
    """Run the command in-process; assert exit 2, one `error: ` line mentioning each of
    `mentions`, no traceback, and nothing written at `out` or beside it."""
    before = _listing(out.parent) if out is not None and out.parent.is_dir() else None
    existed = out is not None and out.parent.exists()
    code = main([str(a) for a in argv])
    stdout, stderr = capfd.readouterr()
    assert code == 2, stderr
    assert "Traceback" not in stdout + stderr
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for text in mentions:
        assert text in lines[0], lines[0]
    if out is not None:
        assert not out.exists()
        if not existed:  # nothing made its folder
            assert not out.parent.exists()
        elif before is not None:  # no temporary files either
            assert _listing(out.parent) == before
    return lines[0]


def _fit_fails(capfd, folder: Path, mentions, *extra, out: Path | None = None) -> str:
    out = out or folder.parent / "result" / "FIT.json"
    argv = ["fit", folder / "scene.json", "--out", out, "--max-steps", 2, *extra]
    return _check_bad_input(capfd, argv, mentions, out=out)


# --- fit: scene.json as text --------------------------------------------------------------


def _sub(pattern: str, replacement: str):
    def change(text: str) -> str:
        new, n = re.subn(pattern, replacement, text, count=1)
        assert n == 1, pattern
        return new

    return change


_TEXT_CASES = {
    "malformed": (_sub(",", ",,"), ["scene.json", "invalid JSON"]),
    "truncated": (lambda t: t[: len(t) // 2], ["scene.json", "invalid JSON"]),
    "empty": (lambda t: "", ["scene.json", "empty"]),
    "blank": (lambda t: " \n\t", ["scene.json", "empty"]),
    "not utf-8": (lambda t: "\udcff\udcfe" + t, ["scene.json", "UTF-8"]),
    "a list": (lambda t: f"[{t}]", ["scene.json", "must be a JSON object"]),
    "duplicate key": (
        _sub(r'"material": \{', '"material": {"shininess": 3, '),
        ["scene.json", "material", "'shininess' appears more than once"],
    ),
    "NaN": (_sub(r'"shininess": [-+.e\d]+', '"shininess": NaN'), ["material.shininess", "finite"]),
    "-Infinity": (_sub(r'"width": \d+', '"width": -Infinity'), ["views[0].width", "finite"]),
    "1e999": (_sub(r'"height": \d+', '"height": 1e999'), ["views[0].height", "finite"]),
    "nested too deep": (lambda t: "[" * 100000, ["scene.json", "JSON"]),
}


@pytest.mark.parametrize("case", list(_TEXT_CASES))
def test_fit_broken_json_text(image_set, capfd, case):
    change, mentions = _TEXT_CASES[case]
    path = image_set / "scene.json"
    path.write_bytes(change(path.read_text()).encode("utf-8", "surrogateescape"))
    _fit_fails(capfd, image_set, mentions)


def test_fit_missing_scene_file_and_folder(image_set, capfd):
    _fit_fails(capfd, image_set / "nowhere", ["nowhere/scene.json", "no such file"])
    (image_set / "scene.json").unlink()
    (image_set / "scene.json").mkdir()
    _fit_fails(capfd, image_set, ["scene.json", "directory"])


# --- fit: fields, types, ranges -----------------------------------------------------------


def _set(path: str, value):
    """A change that sets the field at a dotted path (digits index lists)."""

    def change(data):
        *parents, last = [int(k) if k.isdigit() else k for k in path.split(".")]
        for key in parents:
            data = data[key]
        data[last] = value

    return change


def _delete(path: str):
    def change(data):
        *parents, last = [int(k) if k.isdigit() else k for k in path.split(".")]
        for key in parents:
            data = data[key]
        del data[last]

    return change


_FIELD_CASES = {
    # missing and unknown fields
    "no views": (_delete("views"), ["scene.json", "missing required key 'views'"]),
    "no mesh": (_delete("mesh"), ["missing required key 'mesh'"]),
    "view without width": (_delete("views.1.width"), ["views[1]", "'width'"]),
    "unknown key": (_set("material.difuse", [0.5] * 3), ["material", "'difuse'", "'diffuse'"]),
    "unknown top key": (_set("comment", "hi"), ["scene.json", "'comment'"]),
    # wrong types
    "string number": (_set("material.shininess", "17"), ["material.shininess", "number"]),
    "bool number": (_set("material.shininess", True), ["material.shininess", "number"]),
    "string width": (_set("views.0.width", "24"), ["views[0].width"]),
    "fraction width": (_set("views.0.width", 24.5), ["views[0].width", "whole number"]),
    "short colour": (_set("material.diffuse", [0.5, 0.5]), ["material.diffuse", "list of 3"]),
    "string colour": (_set("material.diffuse.1", "red"), ["material.diffuse[1]", "number"]),
    "null colour": (_set("material.diffuse", None), ["material.diffuse"]),
    "lights an object": (_set("lights", {}), ["lights", "list"]),
    "views empty": (_set("views", []), ["views", "at least one view"]),
    "int flag": (_set("light_model.clamp", 1), ["light_model.clamp", "true or false"]),
    "format": (_set("format", "invlight.scene/2"), ["format", "invlight.scene/1"]),
    "shading": (_set("shading", "phong"), ["shading", "phong"]),
    "encoding": (_set("views.0.encoding", "gamma"), ["views[0].encoding", "gamma"]),
    # out of range
    "cutoff 120": (_set("lights.0.spot_cutoff", 120), ["lights[0].spot_cutoff", "120"]),
    "cutoff -1": (_set("lights.0.spot_cutoff", -1), ["lights[0].spot_cutoff"]),
    "shininess 200": (_set("material.shininess", 200), ["material.shininess", "128"]),
    "exponent 129": (_set("lights.0.spot_exponent", 129), ["lights[0].spot_exponent"]),
    "negative colour": (_set("material.diffuse.2", -0.1), ["material.diffuse", ">= 0"]),
    "negative light": (_set("lights.1.specular.0", -1), ["lights[1].specular"]),
    "zero attenuation": (
        _set("lights.0.attenuation", [0, 0, 0]),
        ["lights[0].attenuation", "all zero"],
    ),
    "negative attenuation": (_set("lights.0.attenuation.1", -0.5), ["lights[0].attenuation"]),
    "zero spot direction": (_set("lights.0.spot_direction", [0, 0, 0]), ["spot_direction"]),
    "no direction": (_set("lights.0.position", [0, 0, 0, 0]), ["lights[0].position"]),
    "width 0": (_set("views.0.width", 0), ["views[0].width"]),
    "width huge": (_set("views.0.height", 10**9), ["views[0].height"]),
    # non-finite numbers (as Python's json writes them)
    "NaN colour": (_set("material.diffuse.0", math.nan), ["material.diffuse[0]", "finite"]),
    "inf shininess": (_set("material.shininess", math.inf), ["material.shininess", "finite"]),
    "NaN matrix": (_set("views.1.view.0.2", math.nan), ["views[1].view[0][2]", "finite"]),
    "-inf position": (_set("lights.1.position.0", -math.inf), ["lights[1].position[0]"]),
    "huge integer": (_set("material.shininess", 10**400), ["material.shininess", "finite"]),
    # free parameter groups
    "free unknown": (_set("free", ["material.difuse"]), ["free[0]", "'material.diffuse'"]),
    "free light 7": (_set("free", ["lights.7.diffuse"]), ["free[0]", "light 7"]),
    "free light -1": (_set("free", ["lights.-1.diffuse"]), ["free[0]", "lights.-1.diffuse"]),
    "free light 01": (_set("free", ["lights.01.diffuse"]), ["free[0]"]),
    "free number": (_set("free", [3]), ["free[0]", "string"]),
    "free string": (_set("free", "material.diffuse"), ["free", "list"]),
    "free twice": (_set("free", ["material.diffuse"] * 2), ["free[1]", "more than once"]),
    "free empty": (_set("free", []), ["free", "no parameter is free"]),
    "free cutoff 180": (_set("free", ["lights.0.spot_cutoff"]), ["lights.0.spot_cutoff", "180"]),
    # matrices
    "singular view": (
        _set("views.0.view", [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ["views[0].view", "singular"],
    ),
    "zero projection": (_set("views.1.projection", [[0] * 4] * 4), ["views[1].projection"]),
    "3 rows": (_set("views.0.view", [[1, 0, 0, 0]] * 3), ["views[0].view", "4 rows"]),
    "short row": (_set("views.0.projection.2", [0, 0, 1]), ["views[0].projection[2]"]),
    "flat matrix": (_set("views.0.view", list(range(16))), ["views[0].view"]),
    "string matrix": (_set("views.0.view", "identity"), ["views[0].view"]),
    "projective view": (_set("views.0.view.3", [0, 0, 1, 1]), ["views[0].view", "bottom row"]),
    # files named by scene.json
    "absolute mesh": (_set("mesh", "/etc/mesh.ply"), ["mesh", "relative"]),
    "missing mesh": (_set("mesh", "other.ply"), ["mesh", "other.ply", "no such file"]),
    "mesh a folder": (_set("mesh", "images"), ["mesh", "not a file"]),
    "image extension": (_set("views.0.image", "images/000.bmp"), ["views[0].image", ".exr"]),
    "missing image": (_set("views.1.image", "images/009.exr"), ["images/009.exr", "no such file"]),
    "size differs": (
        lambda d: d["views"][0].update(width=32),
        ["images/000.exr", "24x24", "32x24"],
    ),
}


@pytest.mark.parametrize("case", list(_FIELD_CASES))
def test_fit_bad_field(image_set, capfd, case):
    change, mentions = _FIELD_CASES[case]
    _edit(image_set, change)
    _fit_fails(capfd, image_set, mentions)


# --- fit: broken mesh and image files -----------------------------------------------------


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _scramble(path: Path) -> None:
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    start = len(data) // 4  # past the header: the body is garbage
    data[start:] = rng.integers(0, 256, len(data) - start, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


_ASCII_PLY = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
_ASCII_PLY += (
    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
)

_FILE_CASES = {
    "mesh truncated": (lambda f: _truncate(f / "mesh.ply"), ["mesh.ply", "truncated"]),
    "mesh header only": (lambda f: _truncate(f / "mesh.ply", 0.001), ["mesh.ply"]),
    "mesh empty": (lambda f: (f / "mesh.ply").write_bytes(b""), ["mesh.ply"]),
    "mesh garbage": (lambda f: (f / "mesh.ply").write_bytes(b"\x00\xff" * 500), ["mesh.ply"]),
    "mesh scrambled": (lambda f: _scramble(f / "mesh.ply"), ["mesh.ply"]),
    "mesh ascii short": (
        lambda f: (f / "mesh.ply").write_text(_ASCII_PLY + "0 0 0\n1 0 0\n"),
        ["mesh.ply", "truncated"],
    ),
    "mesh bad index": (
        lambda f: (f / "mesh.ply").write_text(_ASCII_PLY + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
        ["mesh.ply", "vertex 7"],
    ),
    "mesh NaN vertex": (
        lambda f: (f / "mesh.ply").write_text(_ASCII_PLY + "0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n"),
        ["mesh.ply", "vertex 1", "finite"],
    ),
    "mesh far vertex": (
        lambda f: (f / "mesh.ply").write_text(_ASCII_PLY + "0 0 0\n1e20 0 0\n0 1 0\n3 0 1 2\n"),
        ["mesh.ply", "vertex 1", "within"],
    ),
    "mesh no faces": (
        lambda f: (f / "mesh.ply").write_text(
            _ASCII_PLY.replace("face 1", "face 0") + "0 0 0\n1 0 0\n0 1 0\n"
        ),
        ["mesh.ply", "no faces"],
    ),
    "image missing": (lambda f: (f / "images/001.exr").unlink(), ["001.exr", "no such file"]),
    "image truncated": (lambda f: _truncate(f / "images/000.exr"), ["000.exr", "truncated"]),
    "image header only": (lambda f: _truncate(f / "images/001.exr", 0.05), ["001.exr"]),
    "image empty": (lambda f: (f / "images/000.exr").write_bytes(b""), ["000.exr"]),
    "image scrambled": (lambda f: _scramble(f / "images/001.exr"), ["001.exr"]),
    "image is text": (lambda f: (f / "images/000.exr").write_text("hello"), ["000.exr"]),
    "image a folder": (
        lambda f: ((f / "images/000.exr").unlink(), (f / "images/000.exr").mkdir()),
        ["000.exr", "not a file"],
    ),
    "image too small": (
        lambda f: _write_exr(f / "images/001.exr", np.zeros((24, 20, 3))),
        ["001.exr", "20x24"],
    ),
    "image NaN": (
        lambda f: _write_exr(f / "images/000.exr", np.full((24, 24, 3), np.nan)),
        ["000.exr", "NaN"],
    ),
    "image no RGB": (lambda f: _write_exr(f / "images/000.exr", None), ["000.exr", "channels"]),
}


def _write_exr(path: Path, pixels) -> None:
    """An EXR with any values (write_image refuses NaN), or with only a Y channel."""
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    if pixels is None:
        channels = {"Y": np.zeros((24, 24), np.float32)}
    else:
        channels = {"RGB": np.ascontiguousarray(pixels, np.float32)}
    OpenEXR.File(header, channels).write(str(path))


@pytest.mark.parametrize("case", list(_FILE_CASES))
def test_fit_broken_file(image_set, capfd, case):
    # capfd, not capsys: decoders written in C must not print to the process's stderr.
    damage, mentions = _FILE_CASES[case]
    damage(image_set)
    _fit_fails(capfd, image_set, mentions)


def test_huge_and_tiny_normals_in_the_mesh_file_are_made_unit(image_set):
    # Finite normals whose squares overflow or underflow once lost their direction.
    header = _ASCII_PLY.replace(
        "property float z\n",
        "property float z\n" + "".join(f"property double {c}\n" for c in ("nx", "ny", "nz")),
    )
    rows = "0 0 0 1e200 0 1e200\n1 0 0 0 1e-200 0\n0 1 0 0 0 3\n3 0 1 2\n"
    (image_set / "mesh.ply").write_text(header + rows)
    normals = load_scene(image_set / "scene.json").vertex_normals
    expected = [[2**-0.5, 0, 2**-0.5], [0, 1, 0], [0, 0, 1]]
    np.testing.assert_allclose(normals, expected, rtol=1e-15)


@pytest.fixture(scope="module")
def pristine_integer(tmp_path_factory) -> dict[str, Path]:
    """One-view sets stored as 8-bit PNG, 16-bit PNG (invlight's own decoder) and TIFF."""
    sets = {}
    for name, fmt, noise in [
        ("png", "png", "none"),
        ("png16", "png", "bits:16"),
        ("tiff", "tiff", "none"),
    ]:
        sets[name] = tmp_path_factory.mktemp(name) / "set"
        s = data_synth.make("directional_emissive", size=(24, 24), views=1, format=fmt, noise=noise)
        s.write(sets[name])
    return sets


def _damage_tiff_tags(path: Path) -> None:
    """Give every tag of the first IFD an invalid type: tifffile logs each and reads on."""
    raw = bytearray(path.read_bytes())
    (ifd,) = struct.unpack_from("<I", raw, 4)
    (count,) = struct.unpack_from("<H", raw, ifd)
    for i in range(count):
        struct.pack_into("<H", raw, ifd + 2 + 12 * i + 2, 0xFFFF)
    path.write_bytes(bytes(raw))


_INTEGER_CASES = {
    "png truncated": ("png", lambda p: _truncate(p), ["000.png", "truncated"]),
    "png scrambled": ("png", _scramble, ["000.png"]),
    "png not png": ("png", lambda p: p.write_text("GIF89a"), ["000.png", "PNG"]),
    "png16 truncated": ("png16", lambda p: _truncate(p), ["000.png", "truncated"]),
    "png16 scrambled": ("png16", _scramble, ["000.png"]),
    "tiff truncated": ("tiff", lambda p: _truncate(p), ["000.tiff", "TIFF"]),
    "tiff bad tags": ("tiff", _damage_tiff_tags, ["000.tiff"]),
    "tiff float": (
        "tiff",
        lambda p: tifffile.imwrite(p, np.zeros((24, 24, 3), np.float32), photometric="rgb"),
        ["000.tiff", "float32"],
    ),
    "tiff empty": ("tiff", lambda p: p.write_bytes(b""), ["000.tiff"]),
}


@pytest.mark.parametrize("case", list(_INTEGER_CASES))
def test_fit_broken_integer_image(pristine_integer, tmp_path, capfd, case):
    kind, damage, mentions = _INTEGER_CASES[case]
    folder = tmp_path / "set"
    shutil.copytree(pristine_integer[kind], folder)
    (image,) = (folder / "images").iterdir()
    damage(image)
    _fit_fails(capfd, folder, mentions)


# --- fit: views that do not see the mesh --------------------------------------------------


def _turn_away(view: list) -> list:
    """The view matrix of a camera at the same place looking the opposite way."""
    return (np.diag([-1.0, 1.0, -1.0, 1.0]) @ np.asarray(view)).tolist()


@pytest.mark.parametrize("which", [[1], [0, 1]], ids=["one view", "every view"])
def test_fit_views_that_see_nothing(image_set, capfd, which):
    # A view whose camera sees none of the mesh carries no information: most likely its
    # matrix is wrong (transposed, inverted), so it is an error even when others see it.
    def change(data):
        for i in which:
            data["views"][i]["view"] = _turn_away(data["views"][i]["view"])

    _edit(image_set, change)
    _fit_fails(capfd, image_set, [f"views[{which[0]}]", "no pixel"])


def test_fit_transposed_view_matrix(image_set, capfd):
    # The classic mistake: a column-major matrix (its translation in the bottom row).
    _edit(
        image_set, lambda d: d["views"][0].update(view=np.transpose(d["views"][0]["view"]).tolist())
    )
    _fit_fails(capfd, image_set, ["views[0].view", "bottom row"])


# --- fit: options and the output path -----------------------------------------------------


@pytest.mark.parametrize(
    "extra, mentions",
    [
        (["--free", "material.difuse"], ["--free[0]", "'material.diffuse'"]),
        (["--free", "lights.5.diffuse"], ["--free[0]", "light 5"]),
        (["--free", "auto", "material.diffuse"], ["--free[0]", "'auto'"]),
        (["--max-steps", "-1"], ["--max-steps", "-1"]),
        (["--max-steps", "ten"], ["--max-steps", "ten"]),
        (["--loss-scale", "0"], ["--loss-scale"]),
        (["--loss-scale", "nan"], ["--loss-scale"]),
        (["--solver", "newton"], ["--solver", "newton"]),
        (["--dtype", "float16"], ["--dtype", "float16"]),
        (["--bogus"], ["--bogus"]),
        (["--subsample", "half"], ["--subsample", "half"]),
        (["--subsample", "1,0.25"], ["subsample", "ascending"]),
        (["--subsample", "0"], ["subsample", "(0, 1]"]),
    ],
)
def test_fit_bad_option(image_set, capfd, extra, mentions):
    _fit_fails(capfd, image_set, mentions, *extra)


def test_fit_out_cannot_be_written(image_set, tmp_path, capfd):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    # Every one is refused before the scene is even read: it fails in a second, not after
    # a fit.  The scene is broken too, to prove that the path is checked first.
    (image_set / "scene.json").write_text("{")
    for out in (blocker / "FIT.json", blocker / "deeper" / "FIT.json"):
        _fit_fails(capfd, image_set, ["--out", str(out), "not a folder"], out=out)
    _check_bad_input(capfd, ["fit", image_set / "scene.json", "--out", tmp_path], ["is a folder"])
    assert blocker.read_text() == "not a folder"


def test_fit_out_is_the_scene(image_set, capfd):
    scene = image_set / "scene.json"
    text = scene.read_text()
    _check_bad_input(capfd, ["fit", scene, "--out", scene], ["--out", "scene file itself"])
    # The image set's folder stands for its scene.json.
    _check_bad_input(capfd, ["fit", image_set, "--out", scene], ["--out", "scene file itself"])
    assert scene.read_text() == text


def test_the_folder_of_a_broken_set_is_read_as_its_scene(image_set, capfd):
    _edit(image_set, _set("material.shininess", -3))
    out = image_set.parent / "result" / "FIT.json"
    argv = ["fit", image_set, "--out", out]
    _check_bad_input(capfd, argv, ["set/scene.json", "material.shininess"], out=out)


def test_fit_report_cannot_be_written(image_set, tmp_path, capfd):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    _fit_fails(capfd, image_set, ["--report", "not a folder"], "--report", blocker)


def test_debug_shows_the_traceback(image_set):
    (image_set / "scene.json").write_text("[]")
    with pytest.raises(InvlightError, match="must be a JSON object"):
        main(["--debug", "fit", str(image_set / "scene.json"), "--out", "FIT.json"])


def test_a_bug_is_an_internal_error_in_one_line(image_set, capfd, monkeypatch):
    def broken(path):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr("invlight._scene.load_scene", broken)
    out = image_set.parent / "out" / "FIT.json"
    assert main(["fit", str(image_set / "scene.json"), "--out", str(out)]) == 1
    stdout, stderr = capfd.readouterr()
    assert stderr == (
        "internal error: ZeroDivisionError: float division by zero "
        "(run with --debug for a traceback)\n"
    )
    assert not out.parent.exists()


def test_no_command_and_no_arguments(capfd):
    _check_bad_input(capfd, [], ["invlight", "command"])
    _check_bad_input(capfd, ["fit"], ["scene"])
    _check_bad_input(capfd, ["frobnicate"], ["frobnicate"])


# --- render, synth, bench -----------------------------------------------------------------


def test_render_bad_scene(image_set, tmp_path, capfd):
    out = tmp_path / "renders"
    _edit(image_set, _set("material.shininess", 200))
    argv = ["render", image_set / "scene.json", "--out", out]
    _check_bad_input(capfd, argv, ["scene.json", "material.shininess"], out=out / "x")
    (image_set / "scene.json").write_text('{"format": ')
    _check_bad_input(capfd, argv, ["scene.json", "invalid JSON"], out=out / "x")
    assert not out.exists()


def test_render_out_cannot_be_written(image_set, tmp_path, capfd):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    scene = image_set / "scene.json"
    _check_bad_input(capfd, ["render", scene, "--out", blocker], ["--out", "not a folder"])
    out = blocker / "renders"
    _check_bad_input(capfd, ["render", scene, "--out", out], ["--out", "not a folder"])


@pytest.mark.parametrize(
    "extra, mentions",
    [
        (["--preset", "teapot"], ["unknown preset 'teapot'", "spot_sphere"]),
        (["--noise", "gaussian:abc"], ["gaussian"]),
        (["--noise", "sparkles"], ["sparkles"]),
        (["--noise", "gaussian:-1"], ["gaussian"]),
        (["--size", "0x10"], ["size (0, 10)", "[1, 4096]"]),
        (["--size", "big"], ["--size", "big"]),
        (["--size", "10x"], ["--size", "10x"]),
        (["--size", "99999x10"], ["size"]),
        (["--views", "0"], ["views 0"]),
        (["--seed", "-1"], ["seed -1"]),
        (["--format", "jpeg"], ["--format", "jpeg"]),
    ],
)
def test_synth_bad_argument(tmp_path, capfd, extra, mentions):
    out = tmp_path / "set"
    argv = ["synth", "--preset", "directional_emissive", "--out", out, "--size", "8x8", *extra]
    _check_bad_input(capfd, argv, mentions, out=out)


def test_synth_out_cannot_be_written(tmp_path, capfd):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for out in (blocker, blocker / "set"):
        argv = ["synth", "--preset", "directional_emissive", "--out", out, "--size", "8x8"]
        _check_bad_input(capfd, argv, ["--out", "not a folder"])
    _check_bad_input(capfd, ["synth", "--out", tmp_path / "set"], ["--preset"])
    assert _listing(tmp_path) == ["a-file"]


def test_bench_out_cannot_be_written(tmp_path, capfd):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # Checked before the benchmark is even imported: these return at once.
    for out in (blocker / "bench.json", blocker / "deeper" / "bench"):
        _check_bad_input(capfd, ["bench", "--quick", "--out", out], ["--out", "not a folder"])
    _check_bad_input(capfd, ["bench", "--quick"], ["--out"])


# --- real processes -----------------------------------------------------------------------


def test_a_real_process_prints_one_line(image_set, tmp_path):
    # OpenEXR's C library reports a damaged file on the process's own stdout and stderr;
    # only our one line may reach the user.
    _truncate(image_set / "images/001.exr")
    out = tmp_path / "FIT.json"
    cmd = [sys.executable, "-m", "invlight.cli", "fit", str(image_set / "scene.json")]
    proc = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: "), proc.stderr
    assert "001.exr" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def _reader(stream, chunks: list[bytes]) -> threading.Thread:
    def run():
        while chunk := stream.read1(4096):
            chunks.append(chunk)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_ctrl_c_stops_a_fit(image_set, tmp_path):
    """SIGINT in the middle of a long fit: exit 130 at once, with no FIT.json or a complete
    one marked interrupted."""
    out = tmp_path / "out" / "FIT.json"
    cmd = [sys.executable, "-m", "invlight.cli", "fit", str(image_set / "scene.json")]
    cmd += ["--out", str(out), "--solver", "adam", "--max-steps", "10000000", "--progress"]
    chunks: list[bytes] = []
    with subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) as proc:
        reader = _reader(proc.stderr, chunks)
        try:
            deadline = time.monotonic() + 240  # start-up and compiling, on a busy machine
            while b"".join(chunks).count(b"step") < 5:  # the progress bar: in the step loop
                assert proc.poll() is None, b"".join(chunks).decode()
                assert time.monotonic() < deadline, "the fit never reached its step loop"
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            sent = time.monotonic()
            code = proc.wait(timeout=60)
            elapsed = time.monotonic() - sent
        finally:
            if proc.poll() is None:
                proc.kill()
        reader.join(timeout=10)
    stderr = b"".join(chunks).decode()
    assert code == 130, stderr
    assert "Traceback" not in stderr
    assert elapsed < 2.0, f"took {elapsed:.1f} s to stop"
    if out.exists():
        fit = json.loads(out.read_text())
        assert fit["format"] == "invlight.fit/1"
        assert fit["stats"]["status"] == "interrupted"
        assert fit["stats"]["steps"] >= 5
    if out.parent.exists():  # no temporary file left beside it
        assert [p.name for p in out.parent.iterdir()] == ([out.name] if out.exists() else [])


def test_an_interrupted_fit_writes_its_fit_json_and_exits_130(image_set, capfd, monkeypatch):
    # What the CLI does with a fit that returns after Ctrl-C (fitters.fit catches it).
    class Interrupted:
        stats = types.SimpleNamespace(
            status=fitters.Status.interrupted, steps=7, seconds=1.0, rmse=0.1, fit_quality={}
        )
        warnings = ["the solver stopped before converging (interrupted) after 7 steps"]
        converged = False

        def to_json(self):
            return {"format": "invlight.fit/1", "stats": {"status": "interrupted", "steps": 7}}

    monkeypatch.setattr(fitters, "fit", lambda *args, **kwargs: Interrupted())
    out = image_set.parent / "out" / "FIT.json"
    assert main(["fit", str(image_set / "scene.json"), "--out", str(out)]) == 130
    assert json.loads(out.read_text())["stats"]["status"] == "interrupted"
    assert [p.name for p in out.parent.iterdir()] == ["FIT.json"]
    stdout, stderr = capfd.readouterr()
    assert stdout.startswith("interrupted after 7 steps")
    assert stderr.startswith("warning: ")


# --- fuzzing: mutated scene files load and fit, or fail with InvlightError ----------------


def _paths(value, here=()):
    """Every location in a JSON value, as a tuple of keys and indices."""
    yield here
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, (*here, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _paths(item, (*here, i))


def _at(value, path):
    for key in path:
        value = value[key]
    return value


def _finite_number(x) -> bool:
    return type(x) in (int, float) and abs(x) < 1e300  # False for NaN too


def _to_text(value, duplicate=None, here=()) -> str:
    """JSON text as json.dumps writes it (NaN and Infinity included), with the first key of
    the object at `duplicate` written twice."""
    if isinstance(value, dict):
        items = [f"{json.dumps(k)}: {_to_text(v, duplicate, (*here, k))}" for k, v in value.items()]
        if here == duplicate and items:
            items.append(items[0])
        return "{" + ", ".join(items) + "}"
    if isinstance(value, list):
        return (
            "[" + ", ".join(_to_text(v, duplicate, (*here, i)) for i, v in enumerate(value)) + "]"
        )
    return json.dumps(value)


_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e308, -1e308, 5e-324, 180, 90.0000001, 128.5, 16385, 10**400]),
    st.text(max_size=8),
    st.sampled_from(["material.diffuse", "lights.1.specular", "images/000.exr", "mesh.ply"]),
)
_VALUES = _SCALARS | st.recursive(
    _SCALARS,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=8,
)
# Perturbing numbers is weighted up: it makes scenes that load, and so reach the fit.
_KINDS = ["perturb"] * 4 + ["delete", "replace", "replace", "add key", "duplicate"]
_KINDS += ["truncate", "corrupt"]


def _mutate(data: st.DataObject, scene) -> tuple[str, str]:
    """One random mutation of parsed scene.json `scene`: (the new text, what was done)."""
    kind = data.draw(st.sampled_from(_KINDS))
    locations = list(_paths(scene))
    objects = [p for p in locations if isinstance(_at(scene, p), dict) and _at(scene, p)]
    numbers = [p for p in locations if _finite_number(_at(scene, p))]
    duplicate, what = None, kind
    if kind in ("delete", "replace") and len(locations) > 1:
        path = data.draw(st.sampled_from(locations[1:]))
        parent = _at(scene, path[:-1])
        if kind == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(_VALUES)
        what = f"{kind} {path}"
    elif kind == "perturb" and numbers:
        path = data.draw(st.sampled_from(numbers))
        parent, old = _at(scene, path[:-1]), _at(scene, path)
        how = data.draw(st.sampled_from(["negate", "zero", "scale", "shift", "round", "tiny"]))
        x = data.draw(st.floats(-1e3, 1e3, allow_nan=False))
        new = {"negate": -old, "zero": 0, "scale": old * x, "shift": old + x, "tiny": old * 1e-300}
        parent[path[-1]] = new.get(how, round(old))
        what = f"{how} {path} by {x}"
    elif kind == "add key" and objects:
        path = data.draw(st.sampled_from(objects))
        _at(scene, path)[data.draw(st.text(max_size=12))] = data.draw(_SCALARS)
        what = f"add a key at {path}"
    elif kind == "duplicate" and objects:
        duplicate = data.draw(st.sampled_from(objects))
        what = f"duplicate a key at {duplicate}"
    text = _to_text(scene, duplicate)
    if kind == "truncate":
        text = text[: data.draw(st.integers(0, len(text) - 1))]
    elif kind == "corrupt":
        i = data.draw(st.integers(0, len(text) - 1))
        text = text[:i] + data.draw(st.text(min_size=1, max_size=3)) + text[i + 1 :]
    return text, what


def _damage(data: st.DataObject, path: Path) -> None:
    """Overwrite, insert or cut bytes of a file: headers, counts, floats and indices."""
    raw = path.read_bytes()
    start = data.draw(st.integers(0, len(raw) - 1))
    junk = data.draw(st.binary(min_size=1, max_size=16))
    how = data.draw(st.sampled_from(["overwrite", "insert", "cut"]))
    rest = {"overwrite": raw[start + len(junk) :], "insert": raw[start:], "cut": b""}[how]
    path.write_bytes(raw[:start] + junk + rest)
    note(f"{how} {path.name} at byte {start} of {len(raw)} with {junk!r}")


class _Validated(Exception):
    """Raised in place of the fit's numerical work, once every input has been checked."""


def _stop_after_checks(real):
    def make_problem(*args, **kwargs):
        real(*args, **kwargs)
        raise _Validated

    return make_problem


@settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_fuzzed_scene_files_fail_only_with_invlight_error(pristine, image_set, data):
    """Loading, and fitting what loads, raises nothing but InvlightError, whose message is
    one line.  The fit stops once it has checked its inputs (make_problem, the last check,
    has run): compiling a fit for every distinct scene would take seconds each."""
    # Restored first, not last: a draw may end an example anywhere (hypothesis's StopTest).
    for path in pristine.rglob("*"):
        if path.is_file():
            shutil.copyfile(path, image_set / path.relative_to(pristine))
    scene_json = image_set / "scene.json"
    value = _read(image_set)
    text = scene_json.read_text()
    for _ in range(data.draw(st.integers(0, 3), label="mutations")):
        text, what = _mutate(data, value)
        note(what)
        try:
            value = json.loads(text)
        except ValueError:
            break  # no longer JSON: mutate it no further
    scene_json.write_text(text, encoding="utf-8", errors="surrogatepass")
    victim = data.draw(st.sampled_from([None, "mesh.ply", "images/000.exr", "images/001.exr"]))
    if victim is not None:
        _damage(data, image_set / victim)
    try:
        scene = load_scene(scene_json)
    except InvlightError as e:
        assert "\n" not in str(e) and "scene.json" in str(e), str(e)
        return
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fitters._fit, "make_problem", _stop_after_checks(fitters._fit.make_problem))
        try:
            fitters.fit(scene, max_steps=2)
        except _Validated:
            pass
        except InvlightError as e:
            assert "\n" not in str(e), str(e)


@pytest.mark.slow
@settings(
    max_examples=4,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_fuzzed_values_fit_or_fail_with_invlight_error(pristine, image_set, data):
    """Whole fits (each compiles, ~10-30 s) of scenes whose material and light values are
    scaled anywhere in or out of their ranges: a fit or an InvlightError, and a FIT.json
    without NaN."""
    scene_json = image_set / "scene.json"
    value = _read(pristine)
    records = [p for p in _paths(value) if p[:1] != ("views",) and _finite_number(_at(value, p))]
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(records))
        factor = data.draw(st.sampled_from([0.0, 0.5, 2.0, 10.0, 1e6]))
        _at(value, path[:-1])[path[-1]] = _at(value, path) * factor
        note(f"{path} scaled by {factor}")
    scene_json.write_text(json.dumps(value))
    try:
        result = fitters.fit(load_scene(scene_json), max_steps=2)
    except InvlightError as e:
        assert "\n" not in str(e), str(e)
        return
    json.dumps(result.to_json(), allow_nan=False)


# --- trust (issue #12): camera checks, overwrites, fit quality ------------------------------


def test_check_prints_a_table_and_passes_a_good_set(image_set, capfd):
    assert main(["check", str(image_set)]) == 0
    stdout, stderr = capfd.readouterr()
    assert "verdict" in stdout and stdout.count(" ok") == 2 and stderr == ""


def test_check_names_a_camera_given_as_camera_to_world(image_set, capfd):
    _edit(
        image_set,
        lambda d: d["views"][1].update(view=np.linalg.inv(d["views"][1]["view"]).tolist()),
    )
    assert main(["check", str(image_set)]) == 2
    stdout, stderr = capfd.readouterr()
    assert "bad" in stdout and "views[1] (images/001.exr)" in stderr and "camera-to-world" in stderr
    # fit runs the same check first: exit 2, one line, nothing written.
    _fit_fails(capfd, image_set, ["views[1]", "OpenCV"])


@pytest.mark.parametrize(
    "matrix, words",
    [
        (np.diag([-1.0, -1.0, -1.0, 1.0]), "negative determinant"),
        (np.diag([2.0, 2.0, 2.0, 1.0]), "a scale"),
        (np.array([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "a shear"),
    ],
    ids=["negated", "scaled", "sheared"],
)
def test_view_matrices_must_be_rotations(image_set, capfd, matrix, words):
    _edit(image_set, lambda d: d["views"][1].update(view=(matrix @ d["views"][1]["view"]).tolist()))
    _fit_fails(capfd, image_set, ["views[1].view", words])


def test_synth_refuses_to_overwrite_without_force(tmp_path, capfd):
    out = tmp_path / "set"
    argv = ["synth", "--preset", "degenerate", "--size", "16x16", "--views", "1", "--out", out]
    out.joinpath("images").mkdir(parents=True)
    out.joinpath("images", "000.exr").write_bytes(b"the user's own")
    _check_bad_input(capfd, argv, ["000.exr", "exists", "--force"])
    assert out.joinpath("images", "000.exr").read_bytes() == b"the user's own"
    assert main([str(a) for a in argv + ["--force"]]) == 0
    capfd.readouterr()
    assert out.joinpath("images", "000.exr").read_bytes() != b"the user's own"


def test_render_refuses_to_overwrite_without_force(image_set, tmp_path, capfd):
    out = tmp_path / "rendered"
    (out / "images").mkdir(parents=True)
    (out / "images" / "001.exr").write_bytes(b"mine")
    _check_bad_input(capfd, ["render", image_set, "--out", out], ["001.exr", "--force"])
    assert (out / "images" / "001.exr").read_bytes() == b"mine"
    assert main(["render", str(image_set), "--out", str(out), "--force"]) == 0


@pytest.mark.parametrize("target", ["mesh.ply", "images/000.exr"])
def test_fit_out_is_never_an_input(image_set, capfd, target):
    before = (image_set / target).read_bytes()
    argv = ["fit", image_set / "scene.json", "--out", image_set / target]
    _check_bad_input(capfd, argv, ["--out", "is the"])
    assert (image_set / target).read_bytes() == before


def test_fit_report_refuses_to_overwrite(image_set, tmp_path, capfd):
    report = tmp_path / "report"
    report.mkdir()
    (report / "cost.png").write_bytes(b"mine")
    _fit_fails(capfd, image_set, ["cost.png", "--force"], "--report", report)


def test_drop_views_bad_values(image_set, capfd):
    _fit_fails(capfd, image_set, ["--drop-views 5", "views 0 to 1"], "--drop-views", "5")
    _fit_fails(capfd, image_set, ["no view has this image"], "--drop-views", "x.exr")
    _fit_fails(capfd, image_set, ["no view to fit"], "--drop-views", "0,1")


def test_fit_writes_quality_and_a_black_view_exits_4(image_set, tmp_path, capfd):
    out = tmp_path / "good.json"
    assert main(["fit", str(image_set), "--out", str(out), "--quiet"]) == 0
    stdout, _ = capfd.readouterr()
    stats = json.loads(out.read_text())["stats"]
    assert stats["fit_quality"]["verdict"] == "good" and "fit quality: good" in stdout
    assert [v["name"] for v in stats["views"]] == ["views[0] (images/000.exr)",
                                                  "views[1] (images/001.exr)"]
    assert {"rmse", "pixels", "abs_residual_p99", "floor"} <= stats["views"][0].keys()
    from invlight import write_image

    write_image(image_set / "images" / "001.exr", np.zeros((24, 24, 3), np.float32))
    out = tmp_path / "bad.json"
    assert main(["fit", str(image_set), "--out", str(out), "--quiet"]) == 4
    _, stderr = capfd.readouterr()
    assert json.loads(out.read_text())["stats"]["fit_quality"]["verdict"] == "poor"
    assert "views[1]" in stderr  # the camera check's blank-image warning names it
    # Leaving the bad view out fits the rest well.
    argv = ["fit", str(image_set), "--out", str(out), "--quiet", "--drop-views", "1"]
    assert main(argv) == 0
    assert json.loads(out.read_text())["stats"]["fit_quality"]["verdict"] == "good"
