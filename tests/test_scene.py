"""scene.json and its mesh: round trips, GL defaults, and the errors a user sees."""

import json
import math

import numpy as np
import pytest
import trimesh

from invlight import InvlightError, Light, LightModel, Material
from invlight._camera import look_at, orthographic, perspective
from invlight._image import write_image
from invlight._scene import (
    FREE_FIELDS,
    Scene,
    View,
    check_free,
    load_images,
    load_scene,
    save_scene,
    scene_from_dict,
    scene_to_dict,
)

_RECORD_FIELDS = {
    Material: ("emission", "ambient", "diffuse", "specular", "shininess"),
    Light: (
        "position",
        "ambient",
        "diffuse",
        "specular",
        "spot_direction",
        "spot_exponent",
        "spot_cutoff",
        "attenuation",
    ),
    LightModel: ("ambient", "local_viewer", "clamp", "orthographic_unattenuated"),
}


def _assert_record_equal(a, b):
    assert type(a) is type(b)
    for name in _RECORD_FIELDS[type(a)]:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))


def _valid() -> dict:
    """A small valid scene.json: two lights (one a spotlight), two views, a free list."""
    return {
        "format": "invlight.scene/1",
        "mesh": "mesh.ply",
        "shading": "fragment",
        "light_model": {"ambient": [0.1, 0.1, 0.1], "local_viewer": False, "clamp": True},
        "material": {
            "emission": [0.0, 0.0, 0.0],
            "ambient": [0.2, 0.2, 0.2],
            "diffuse": [0.7, 0.5, 0.3],
            "specular": [0.3, 0.3, 0.3],
            "shininess": 20.0,
        },
        "lights": [
            {"position": [1.0, 2.0, 3.0, 0.0], "diffuse": [0.9, 0.9, 0.9]},
            {
                "position": [0.0, 3.0, 3.0, 1.0],
                "spot_direction": [0.0, -1.0, -1.0],
                "spot_cutoff": 40.0,
                "spot_exponent": 2.0,
                "attenuation": [1.0, 0.1, 0.05],
            },
        ],
        "views": [
            {
                "image": "images/000.exr",
                "width": 32,
                "height": 24,
                "view": look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0)).tolist(),
                "projection": perspective(40.0, 4 / 3, 0.1, 10.0).tolist(),
                "encoding": "linear",
            },
            {
                "image": "images/001.png",
                "width": 16,
                "height": 16,
                "view": look_at((4.0, 1.0, 0.0), (0.0, 0.0, 0.0)).tolist(),
                "projection": orthographic(-1.5, 1.5, -1.5, 1.5, 0.1, 10.0).tolist(),
                "encoding": "srgb",
            },
        ],
        "free": ["material.diffuse", "lights.1.attenuation"],
    }


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=1)


def _write(path, content) -> None:
    """Write a dict as JSON (NaN and Infinity as the literals Python's json writes), or text."""
    if isinstance(content, dict):
        content = json.dumps(content, indent=2)
    if isinstance(content, str):
        content = content.encode("utf-8")
    path.write_bytes(content)


@pytest.fixture
def image_set(tmp_path):
    """A folder holding mesh.ply, written by trimesh's own exporter (float32, no normals)."""
    (tmp_path / "mesh.ply").write_bytes(trimesh.exchange.ply.export_ply(_sphere()))
    return tmp_path


def test_the_valid_example_loads(image_set):
    path = image_set / "scene.json"
    _write(path, _valid())
    scene = load_scene(path)
    assert len(scene.lights) == 2 and len(scene.views) == 2
    assert scene.free == ("material.diffuse", "lights.1.attenuation")
    assert scene.root == image_set
    assert scene.image_path(1) == image_set / "images" / "001.png"
    assert scene.views[1].encoding == "srgb"
    np.testing.assert_array_equal(scene.views[0].view, np.array(_valid()["views"][0]["view"]))


# --- round trip ------------------------------------------------------------------------------


def _scene_in_code() -> Scene:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    views = (
        View(
            "images/000.exr",
            64,
            48,
            look_at((0.0, 0.5, 3.0), (0.0, 0.0, 0.0)),
            perspective(45.0, 64 / 48, 0.5, 20.0),
        ),
        View(
            "images/001.png",
            40,
            40,
            look_at((3.0, 0.0, 0.5), (0.0, 0.1, 0.0)),
            orthographic(-1.0, 1.0, -1.0, 1.0, 0.1, 10.0),
            "srgb",
        ),
        View(
            "images/002.tiff",
            30,
            20,
            look_at((-2.0, 2.0, 2.0), (0.0, 0.0, 0.0)),
            perspective(30.0, 1.5, 0.1, 8.0),
        ),
    )
    lights = (
        Light(position=(0.3, 0.4, 1.0, 0.0), diffuse=(0.9, 0.8, 0.7), specular=(0.5, 0.5, 0.5)),
        Light(
            position=(0.0, 2.5, 2.5, 1.0),
            ambient=(0.05, 0.05, 0.05),
            spot_direction=(0.0, -1.0, -1.0),
            spot_cutoff=35.0,
            spot_exponent=8.0,
            attenuation=(1.0, 0.1, 0.05),
        ),
    )
    return Scene(
        mesh=mesh,
        vertex_normals=mesh.vertex_normals,
        material=Material(diffuse=(0.6, 0.4, 0.2), specular=(0.3, 0.3, 0.3), shininess=32.0),
        lights=lights,
        light_model=LightModel(
            ambient=(0.1, 0.1, 0.2), local_viewer=True, clamp=False, orthographic_unattenuated=True
        ),
        views=views,
        shading="vertex",
        free=("material.diffuse", "lights.1.attenuation", "lights.1.spot_cutoff"),
        mesh_path="geometry/object.ply",
    )


def test_save_then_load_gives_the_same_scene(tmp_path):
    scene = _scene_in_code()
    path = tmp_path / "set" / "scene.json"
    save_scene(scene, path)
    loaded = load_scene(path)

    _assert_record_equal(loaded.material, scene.material)
    _assert_record_equal(loaded.light_model, scene.light_model)
    assert len(loaded.lights) == len(scene.lights)
    for a, b in zip(loaded.lights, scene.lights):
        _assert_record_equal(a, b)
    assert len(loaded.views) == 3
    for a, b in zip(loaded.views, scene.views):
        assert (a.image, a.width, a.height, a.encoding) == (b.image, b.width, b.height, b.encoding)
        np.testing.assert_array_equal(a.view, b.view)
        np.testing.assert_array_equal(a.projection, b.projection)
    assert (loaded.shading, loaded.free, loaded.mesh_path) == (
        scene.shading,
        scene.free,
        scene.mesh_path,
    )
    assert loaded.root == tmp_path / "set"
    # The PLY holds doubles, so the geometry is exactly what was saved, in the same order.
    np.testing.assert_array_equal(loaded.mesh.vertices, scene.mesh.vertices)
    np.testing.assert_array_equal(loaded.mesh.faces, scene.mesh.faces)
    np.testing.assert_allclose(loaded.vertex_normals, scene.vertex_normals, rtol=0, atol=1e-6)
    assert scene_to_dict(loaded) == scene_to_dict(scene)


def test_saved_files_have_the_design_shape_and_no_leftovers(tmp_path):
    scene = _scene_in_code()
    save_scene(scene, tmp_path / "scene.json")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["geometry", "object.ply", "scene.json"]
    data = json.loads((tmp_path / "scene.json").read_text())
    assert list(data) == [
        "format",
        "mesh",
        "shading",
        "light_model",
        "material",
        "lights",
        "views",
        "free",
    ]
    assert data["format"] == "invlight.scene/1"
    assert set(data["material"]) == set(_RECORD_FIELDS[Material])
    assert set(data["lights"][1]) == set(_RECORD_FIELDS[Light])
    assert set(data["light_model"]) == set(_RECORD_FIELDS[LightModel])
    assert set(data["views"][0]) == {"image", "width", "height", "view", "projection", "encoding"}
    assert data["lights"][1]["spot_cutoff"] == 35.0
    assert data["views"][2]["view"] == scene.views[2].view.tolist()


def test_saved_ply_keeps_normals_that_differ_from_computed_ones(tmp_path):
    scene = _scene_in_code()
    tilted = scene.vertex_normals + np.array([0.3, 0.0, 0.0])
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    save_scene(scene.replace(vertex_normals=tilted), tmp_path / "scene.json")
    np.testing.assert_allclose(
        load_scene(tmp_path / "scene.json").vertex_normals, tilted, atol=1e-6
    )


def test_save_without_mesh_writes_only_the_json(tmp_path):
    save_scene(_scene_in_code(), tmp_path / "scene.json", write_mesh=False)
    assert [p.name for p in tmp_path.iterdir()] == ["scene.json"]


def test_save_refuses_a_scene_that_would_not_load_back(tmp_path):
    scene = _scene_in_code()
    bad_view = View("images/x.gif", 8, 8, np.eye(4), np.eye(4))
    with pytest.raises(InvlightError, match=r"views\[0\]\.image: .*\.exr"):
        save_scene(scene.replace(views=(bad_view,)), tmp_path / "scene.json")
    with pytest.raises(InvlightError, match="PLY"):
        save_scene(scene.replace(mesh_path="mesh.obj"), tmp_path / "scene.json")
    with pytest.raises(InvlightError, match="relative"):
        save_scene(scene.replace(mesh_path=str(tmp_path / "m.ply")), tmp_path / "scene.json")
    assert list(tmp_path.iterdir()) == []


def test_replace_returns_a_new_scene():
    scene = _scene_in_code()
    other = scene.replace(shading="fragment", free=["material.specular"])
    assert other.shading == "fragment" and other.free == ("material.specular",)
    assert scene.shading == "vertex" and other.mesh is scene.mesh


def test_scene_rejects_normals_of_the_wrong_shape():
    with pytest.raises(InvlightError, match="vertex_normals"):
        _scene_in_code().replace(vertex_normals=np.zeros((3, 3)))


# --- GL defaults -----------------------------------------------------------------------------


def test_omitted_fields_take_gl_defaults(image_set):
    view = _valid()["views"][0]
    del view["encoding"]
    minimal = {"format": "invlight.scene/1", "mesh": "mesh.ply", "views": [view]}
    _write(image_set / "scene.json", minimal)
    scene = load_scene(image_set / "scene.json")
    _assert_record_equal(scene.material, Material())
    _assert_record_equal(scene.light_model, LightModel())
    assert scene.lights == () and scene.free == ()
    assert scene.shading == "fragment" and scene.views[0].encoding == "linear"
    # The GL values themselves, not just whatever the records default to.
    np.testing.assert_array_equal(scene.material.diffuse, [0.8, 0.8, 0.8])
    np.testing.assert_array_equal(scene.light_model.ambient, [0.2, 0.2, 0.2])
    assert scene.light_model.clamp is True and scene.light_model.local_viewer is False


def test_omitted_light_fields_take_light0_defaults(image_set):
    data = _valid()
    data["lights"] = [{}, {"position": [0.0, 1.0, 0.0, 1.0]}]
    _write(image_set / "scene.json", data)
    empty, placed = load_scene(image_set / "scene.json").lights
    _assert_record_equal(empty, Light())
    np.testing.assert_array_equal(empty.position, [0.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(placed.attenuation, [1.0, 0.0, 0.0])
    assert float(placed.spot_cutoff) == 180.0


def test_lights_may_be_an_empty_list(image_set):
    data = _valid()
    data["lights"], data["free"] = [], ["material.diffuse"]
    _write(image_set / "scene.json", data)
    assert load_scene(image_set / "scene.json").lights == ()


def test_integral_floats_are_accepted_as_sizes(image_set):
    data = _valid()
    data["views"][0]["width"] = 32.0
    _write(image_set / "scene.json", data)
    assert load_scene(image_set / "scene.json").views[0].width == 32


# --- broken scene files ----------------------------------------------------------------------


def _set(*path_and_value):
    """A mutation that sets data[p0][p1]... = value."""
    *path, value = path_and_value

    def mutate(data):
        for key in path[:-1]:
            data = data[key]
        data[path[-1]] = value

    return mutate


def _delete(*path):
    def mutate(data):
        for key in path[:-1]:
            data = data[key]
        del data[path[-1]]

    return mutate


def _text(edit):
    """A mutation of the JSON text (indent=2) rather than of the dict."""
    return lambda data: edit(json.dumps(data, indent=2))


_SINGULAR = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
_PROJECTIVE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -4.0], [0, 0, -1, 0.0]]

BROKEN = [
    # --- the file and its JSON
    pytest.param(lambda d: "", ["file is empty"], id="empty-file"),
    pytest.param(lambda d: "  \n ", ["file is empty"], id="blank-file"),
    pytest.param(
        _text(lambda t: t.replace('"mesh.ply",', '"mesh.ply"', 1)),
        ["line 4 column 3", "invalid JSON", "','"],
        id="missing-comma",
    ),
    pytest.param(_text(lambda t: t[: len(t) // 2]), ["line", "invalid JSON"], id="truncated"),
    pytest.param(_text(lambda t: t + "}"), ["invalid JSON", "Extra data"], id="trailing-brace"),
    pytest.param(lambda d: b"\xff\xfe\x00{", ["UTF-8"], id="not-utf8"),
    pytest.param(lambda d: "[" * 100_000, ["invalid JSON", "nested"], id="deep-nesting"),
    pytest.param(lambda d: json.dumps([d]), ["JSON object", "a list of 1"], id="top-level-list"),
    pytest.param(lambda d: '"scene"', ["JSON object", "'scene'"], id="top-level-string"),
    pytest.param(
        _text(lambda t: '{\n  "mesh": "other.ply",' + t[1:]),
        ["'mesh'", "more than once"],
        id="duplicate-key",
    ),
    # --- format and required keys
    pytest.param(_delete("format"), ["missing required key 'format'"], id="no-format"),
    pytest.param(
        _set("format", "invlight.scene/2"),
        ["format: must be 'invlight.scene/1'", "'invlight.scene/2'"],
        id="wrong-format",
    ),
    pytest.param(_set("format", 1), ["format: must be a string", "got 1"], id="format-number"),
    pytest.param(_delete("mesh"), ["missing required key 'mesh'"], id="no-mesh"),
    pytest.param(_delete("views"), ["missing required key 'views'"], id="no-views"),
    pytest.param(_set("views", []), ["views: must list at least one view"], id="empty-views"),
    pytest.param(_set("views", {}), ["views: must be a list of views"], id="views-object"),
    pytest.param(
        _delete("views", 0, "width"), ["views[0]: missing required key 'width'"], id="no-width"
    ),
    # --- unknown keys at every level
    pytest.param(
        _set("veiws", []), ["unknown key 'veiws'", "allowed keys", "did you mean 'views'"], id="top"
    ),
    pytest.param(
        _set("material", "difuse", [1, 1, 1]),
        ["material: unknown key 'difuse'", "diffuse"],
        id="material-typo",
    ),
    pytest.param(
        _set("lights", 1, "cutoff", 30),
        ["lights[1]: unknown key 'cutoff'", "spot_cutoff"],
        id="light-typo",
    ),
    pytest.param(
        _set("light_model", "two_side", True),
        ["light_model: unknown key 'two_side'", "local_viewer"],
        id="light-model-unknown",
    ),
    pytest.param(
        _set("views", 1, "fov", 40), ["views[1]: unknown key 'fov'", "projection"], id="view-fov"
    ),
    # --- wrong types
    pytest.param(
        _set("material", "shininess", "high"),
        ["material.shininess: must be a number; got 'high'"],
        id="shininess-string",
    ),
    pytest.param(
        _set("material", "shininess", True),
        ["material.shininess: must be a number; got true"],
        id="shininess-bool",
    ),
    pytest.param(
        _set("material", "shininess", None), ["material.shininess", "got null"], id="null"
    ),
    pytest.param(
        _set("material", "diffuse", 0, False),
        ["material.diffuse[0]: must be a number; got false"],
        id="colour-bool",
    ),
    pytest.param(
        _set("material", "diffuse", [0.5, 0.5, 0.5, 1.0]),
        ["material.diffuse: must be a list of 3 numbers; got a list of 4"],
        id="colour-rgba",
    ),
    pytest.param(
        _set("material", "diffuse", 0.5), ["material.diffuse", "list of 3"], id="colour-scalar"
    ),
    pytest.param(
        _set("lights", 0, "position", [1.0, 2.0, 3.0]),
        ["lights[0].position: must be a list of 4 numbers; got a list of 3"],
        id="position-xyz",
    ),
    pytest.param(_set("material", []), ["material: must be a JSON object"], id="material-list"),
    pytest.param(_set("lights", {}), ["lights: must be a list"], id="lights-object"),
    pytest.param(_set("lights", 0, [1]), ["lights[0]: must be a JSON object"], id="light-list"),
    pytest.param(
        _set("light_model", "local_viewer", 1),
        ["light_model.local_viewer: must be true or false; got 1"],
        id="flag-number",
    ),
    pytest.param(
        _set("light_model", "clamp", "yes"), ["light_model.clamp", "true or false"], id="flag-str"
    ),
    pytest.param(_set("mesh", 3), ["mesh: must be a string"], id="mesh-number"),
    # --- non-finite numbers (Python's json reads NaN, Infinity and 1e999 without complaint)
    pytest.param(
        _set("material", "diffuse", 1, math.nan),
        ["material.diffuse[1]: must be a finite number; got NaN"],
        id="nan",
    ),
    pytest.param(
        _set("material", "shininess", math.inf), ["material.shininess", "finite"], id="infinity"
    ),
    pytest.param(
        _text(lambda t: t.replace("40.0", "1e999", 1)),
        ["lights[1].spot_cutoff", "finite"],
        id="overflowing-literal",
    ),
    pytest.param(
        _set("lights", 1, "attenuation", 2, 10**400),
        ["lights[1].attenuation[2]", "finite"],
        id="huge-integer",
    ),
    # --- out of range: the records' own messages, at the JSON path
    pytest.param(
        _set("lights", 0, "spot_cutoff", 120.0),
        ["lights[0].spot_cutoff: must lie in [0, 90] or be 180; got 120.0"],
        id="cutoff-120",
    ),
    pytest.param(
        _set("lights", 1, "spot_cutoff", -1.0), ["lights[1].spot_cutoff", "-1.0"], id="cutoff<0"
    ),
    pytest.param(
        _set("material", "shininess", 129),
        ["material.shininess: must lie in [0, 128]"],
        id="shininess-129",
    ),
    pytest.param(
        _set("lights", 1, "spot_exponent", 200.0),
        ["lights[1].spot_exponent", "[0, 128]"],
        id="exponent-200",
    ),
    pytest.param(
        _set("lights", 1, "attenuation", [0, 0, 0]),
        ["lights[1].attenuation", "all zero"],
        id="attenuation-zero",
    ),
    pytest.param(
        _set("lights", 1, "attenuation", [1.0, -0.1, 0.0]),
        ["lights[1].attenuation", ">= 0"],
        id="attenuation-negative",
    ),
    pytest.param(
        _set("lights", 1, "spot_direction", [0, 0, 0]),
        ["lights[1].spot_direction", "non-zero"],
        id="spot-direction-zero",
    ),
    pytest.param(
        _set("lights", 0, "position", [0, 0, 0, 0]),
        ["lights[0].position", "directional", "non-zero"],
        id="direction-zero",
    ),
    pytest.param(
        _set("material", "diffuse", [0.5, -0.5, 0.5]), ["material.diffuse", ">= 0"], id="neg-rgb"
    ),
    pytest.param(
        _set("light_model", "ambient", [-1, 0, 0]), ["light_model.ambient", ">= 0"], id="neg-amb"
    ),
    # --- choices
    pytest.param(
        _set("shading", "gouraud"),
        ["shading: must be one of 'fragment', 'vertex'; got 'gouraud'"],
        id="shading",
    ),
    pytest.param(
        _set("views", 1, "encoding", "gamma"),
        ["views[1].encoding", "'linear', 'srgb'", "'gamma'"],
        id="encoding",
    ),
    # --- image sizes
    pytest.param(
        _set("views", 0, "width", 2.5),
        ["views[0].width: must be a whole number in [1, 16384]; got 2.5"],
        id="width-2.5",
    ),
    pytest.param(_set("views", 0, "width", True), ["views[0].width", "got true"], id="width-bool"),
    pytest.param(_set("views", 0, "width", 0), ["views[0].width", "[1, 16384]"], id="width-0"),
    pytest.param(_set("views", 0, "width", "32"), ["views[0].width", "'32'"], id="width-str"),
    pytest.param(
        _set("views", 1, "height", 100_000), ["views[1].height", "16384"], id="height-huge"
    ),
    # --- matrices
    pytest.param(
        _set("views", 1, "projection", [[1, 0, 0, 0]] * 3),
        ["views[1].projection: must be a 4x4 matrix of numbers", "got 3 rows"],
        id="projection-3-rows",
    ),
    pytest.param(
        _set("views", 0, "view", 2, [0.0, 0.0, 1.0]),
        ["views[0].view[2]: must be a list of 4 numbers; got a list of 3"],
        id="view-short-row",
    ),
    pytest.param(
        _set("views", 0, "view", 1, 2, "0"),
        ["views[0].view[1][2]: must be a number; got '0'"],
        id="view-string-entry",
    ),
    pytest.param(
        _set("views", 0, "view", 0, 0, math.nan),
        ["views[0].view[0][0]", "finite"],
        id="view-nan",
    ),
    pytest.param(_set("views", 0, "view", "eye"), ["views[0].view", "got 'eye'"], id="view-str"),
    pytest.param(_set("views", 0, "view", _SINGULAR), ["views[0].view", "singular"], id="view-0"),
    pytest.param(
        _set("views", 0, "projection", [[0.0] * 4] * 4),
        ["views[0].projection", "singular"],
        id="projection-zeros",
    ),
    pytest.param(
        _set("views", 0, "view", _PROJECTIVE),
        ["views[0].view: bottom row must be [0, 0, 0, 1]"],
        id="view-projective",
    ),
    # --- paths
    pytest.param(
        _set("views", 0, "image", "/tmp/000.exr"), ["views[0].image", "relative"], id="abs-image"
    ),
    pytest.param(
        _set("views", 0, "image", "C:\\images\\000.exr"),
        ["views[0].image", "relative"],
        id="windows-image",
    ),
    pytest.param(
        _set("views", 1, "image", "images/001.bmp"),
        ["views[1].image: must name a .exr, .png, .tif, .tiff, .jpg, .jpeg file", "001.bmp"],
        id="image-bmp",
    ),
    pytest.param(_set("views", 1, "image", ""), ["views[1].image", "file name"], id="image-empty"),
    pytest.param(_set("views", 1, "image", "a\0.png"), ["views[1].image"], id="image-nul"),
    pytest.param(_set("mesh", "/data/mesh.ply"), ["mesh", "relative"], id="abs-mesh"),
    # --- free parameter groups
    pytest.param(
        _set("free", 1, "material.colour"),
        ["free[1]: unknown parameter group 'material.colour'; expected one of material.emission"],
        id="free-unknown",
    ),
    pytest.param(
        _set("free", 0, "lights.3.diffuse"),
        ["free[0]: 'lights.3.diffuse' names light 3 but the scene has 2 lights"],
        id="free-light-index",
    ),
    pytest.param(
        _set("free", ["material.diffuse", "lights.1.diffuse", "material.diffuse"]),
        ["free[2]: 'material.diffuse' appears more than once"],
        id="free-duplicate",
    ),
    pytest.param(_set("free", 0, 3), ["free[0]: must be a string"], id="free-number"),
    pytest.param(_set("free", "material"), ["free: must be a list"], id="free-string"),
    pytest.param(
        _set("free", 0, "lights.01.diffuse"),
        ["free[0]", "unknown parameter group 'lights.01.diffuse'"],
        id="free-leading-zero",
    ),
    pytest.param(
        _set("free", 0, "light_model.clamp"),
        ["free[0]", "'light_model.clamp'", "light_model.ambient"],
        id="free-not-numeric",
    ),
    pytest.param(
        _set("free", 0, "lights.1.difuse"),
        ["free[0]", "did you mean 'lights.1.diffuse'"],
        id="free-typo",
    ),
]


@pytest.mark.parametrize("mutate, expected", BROKEN)
def test_broken_scene_files_are_reported_where_they_are_wrong(image_set, mutate, expected):
    data = _valid()
    content = mutate(data)
    path = image_set / "scene.json"
    _write(path, data if content is None else content)
    with pytest.raises(InvlightError) as info:
        load_scene(path)
    message = str(info.value)
    assert type(info.value) is InvlightError
    assert message.startswith(f"{path}: ")
    for part in expected:
        assert part in message


def test_the_broken_table_is_large_enough():
    assert len(BROKEN) >= 30


def test_a_missing_scene_file(tmp_path):
    with pytest.raises(InvlightError, match="scene.json: no such file"):
        load_scene(tmp_path / "scene.json")


def test_a_folder_in_place_of_the_scene_file(tmp_path):
    (tmp_path / "scene.json").mkdir()
    with pytest.raises(InvlightError, match="scene.json: is a directory"):
        load_scene(tmp_path / "scene.json")


def test_the_message_uses_the_path_as_given(image_set, monkeypatch):
    data = _valid()
    data["lights"][0]["spot_cutoff"] = 120.0
    (image_set / "sets" / "a").mkdir(parents=True)
    (image_set / "sets" / "a" / "mesh.ply").write_bytes((image_set / "mesh.ply").read_bytes())
    _write(image_set / "sets" / "a" / "scene.json", data)
    monkeypatch.chdir(image_set)
    with pytest.raises(InvlightError) as info:
        load_scene("sets/a/scene.json")
    assert str(info.value) == (
        "sets/a/scene.json: lights[0].spot_cutoff: must lie in [0, 90] or be 180; got 120.0"
    )


def _leaves(value, path=()):
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, (*path, key))
    elif isinstance(value, list):
        yield path  # the list itself, then its items
        for i, item in enumerate(value):
            yield from _leaves(item, (*path, i))
    else:
        yield path


_JUNK = [None, True, "x", [], {}, -1, 0, 3, 1e308, math.nan, 10**400, [[1.0] * 4] * 4]


def test_any_value_anywhere_gives_a_scene_or_an_invlight_error(tmp_path):
    mesh = _sphere()
    paths = list(_leaves(_valid()))
    assert len(paths) > 100
    for path in paths:
        for junk in _JUNK:
            data = _valid()
            _set(*path, junk)(data)
            try:
                scene_from_dict(data, tmp_path, "fuzz.json", mesh=mesh)
            except InvlightError as e:
                assert str(e).startswith("fuzz.json: "), (path, junk, str(e))


# --- mesh errors ---------------------------------------------------------------------------

_PLY_HEADER = (
    "ply\nformat ascii 1.0\nelement vertex 3\n"
    "property float x\nproperty float y\nproperty float z\n{normals}"
    "element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
)


def _ascii_ply(vertices: str, faces: str = "3 0 1 2\n", normals=(), n_faces=1) -> str:
    props = "".join(f"property float {c}\n" for c in normals)
    return _PLY_HEADER.format(normals=props, faces=n_faces) + vertices + faces


def _binary_sphere() -> bytes:
    return trimesh.exchange.ply.export_ply(_sphere())


def _ascii_sphere() -> str:
    return trimesh.exchange.ply.export_ply(_sphere(), encoding="ascii").decode()


MESH_BROKEN = [
    pytest.param(None, ["cannot read 'mesh.ply'", "no such file"], id="missing"),
    pytest.param("folder", ["cannot read 'mesh.ply'", "not a file"], id="folder"),
    pytest.param(b"", ["cannot read 'mesh.ply'", "corrupt"], id="empty"),
    pytest.param(bytes(range(256)) * 8, ["cannot read 'mesh.ply'", "corrupt"], id="garbage"),
    pytest.param(b"ply\nformat binary", ["cannot read 'mesh.ply'"], id="cut-in-header"),
    pytest.param(
        _binary_sphere()[:-100], ["cannot read 'mesh.ply'", "truncated"], id="binary-truncated"
    ),
    pytest.param(
        _ascii_sphere()[: len(_ascii_sphere()) - 300],
        ["'mesh.ply' is truncated", "declares 80 'face' rows"],
        id="ascii-truncated-in-faces",
    ),
    pytest.param(
        _ascii_sphere()[:600],
        ["'mesh.ply' is truncated", "declares 42 'vertex' rows"],
        id="ascii-cut",
    ),
    pytest.param(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
        ["'mesh.ply' has no faces"],
        id="points-only",
    ),
    pytest.param(
        _ascii_ply("0 0 0\nnan 0 0\n0 1 0\n"), ["vertex 1 is not finite"], id="nan-vertex"
    ),
    pytest.param(
        _ascii_ply("0 0 0\n1 0 0\n0 1 0\n", "3 0 1 7\n"),
        ["a face uses vertex 7 but the mesh has 3"],
        id="face-index",
    ),
    pytest.param(
        _ascii_ply("0 0 0 0 1\n1 0 0 0 1\n0 1 0 0 1\n", normals=("nx", "ny")),
        ["'mesh.ply' has vertex normals with only nx, ny"],
        id="normals-2d",
    ),
    pytest.param(
        _ascii_ply("0 0 0 0 0 0\n1 0 0 0 0 1\n0 1 0 0 0 1\n", normals=("nx", "ny", "nz")),
        ["normal of vertex 0 is zero"],
        id="normal-zero",
    ),
    pytest.param(
        _ascii_ply("0 0 0 0 0 1\n1 0 0 inf 0 1\n0 1 0 0 0 1\n", normals=("nx", "ny", "nz")),
        ["normal of vertex 1", "not finite"],
        id="normal-inf",
    ),
]


@pytest.mark.parametrize("content, expected", MESH_BROKEN)
def test_broken_meshes_are_reported(tmp_path, content, expected):
    mesh = tmp_path / "mesh.ply"
    if content == "folder":
        mesh.mkdir()
    elif content is not None:
        _write(mesh, content)
    _write(tmp_path / "scene.json", _valid())
    with pytest.raises(InvlightError) as info:
        load_scene(tmp_path / "scene.json")
    message = str(info.value)
    assert type(info.value) is InvlightError
    assert message.startswith(f"{tmp_path / 'scene.json'}: mesh: ")
    for part in expected:
        assert part in message


def test_a_mesh_format_trimesh_cannot_read(image_set):
    (image_set / "mesh.qqq").write_bytes(b"solid nothing\n")
    data = _valid()
    data["mesh"] = "mesh.qqq"
    _write(image_set / "scene.json", data)
    with pytest.raises(InvlightError, match="mesh: cannot read 'mesh.qqq'"):
        load_scene(image_set / "scene.json")


def test_the_mesh_keeps_its_vertex_order(image_set):
    _write(image_set / "scene.json", _valid())
    scene = load_scene(image_set / "scene.json")
    np.testing.assert_allclose(scene.mesh.vertices, _sphere().vertices, atol=1e-7)
    np.testing.assert_array_equal(scene.mesh.faces, _sphere().faces)


def test_normals_in_the_file_are_kept_and_normalised(tmp_path):
    # Hand-written normals that are neither unit nor what trimesh would compute.
    vertices = "0 0 0 0 0 2\n1 0 0 0 3 4\n0 1 0 1 1 1\n"
    _write(tmp_path / "mesh.ply", _ascii_ply(vertices, normals=("nx", "ny", "nz")))
    _write(tmp_path / "scene.json", _valid())
    normals = load_scene(tmp_path / "scene.json").vertex_normals
    expected = np.array([[0, 0, 1], [0, 0.6, 0.8], [1, 1, 1] / np.sqrt(3)])
    np.testing.assert_allclose(normals, expected, rtol=0, atol=1e-7)


def test_normals_from_trimeshs_float32_exporter_are_kept(tmp_path):
    sphere = _sphere()
    tilted = sphere.vertex_normals + np.array([0.0, 0.5, 0.0])
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces, vertex_normals=tilted, process=False)
    ply = trimesh.exchange.ply.export_ply(mesh, vertex_normal=True)
    (tmp_path / "mesh.ply").write_bytes(ply)
    _write(tmp_path / "scene.json", _valid())
    np.testing.assert_allclose(
        load_scene(tmp_path / "scene.json").vertex_normals, tilted, atol=1e-6
    )


def test_normals_are_computed_when_the_file_has_none(image_set):
    _write(image_set / "scene.json", _valid())
    normals = load_scene(image_set / "scene.json").vertex_normals
    assert normals.dtype == np.float64 and normals.shape == (42, 3)
    np.testing.assert_allclose(normals, _sphere().vertex_normals, atol=1e-6)


def test_unused_vertices_get_a_unit_normal(tmp_path):
    # One triangle in the xz plane (normal -y) and a vertex 3 that no face uses: trimesh
    # gives that vertex a zero normal, the scene the unit placeholder (0, 0, 1).
    ply = _ascii_ply("0 0 0\n1 0 0\n0 0 1\n", "3 0 1 2\n").replace("vertex 3", "vertex 4")
    ply = ply.replace("0 0 1\n3 0 1 2", "0 0 1\n5 5 5\n3 0 1 2")
    _write(tmp_path / "mesh.ply", ply)
    _write(tmp_path / "scene.json", _valid())
    normals = load_scene(tmp_path / "scene.json").vertex_normals
    np.testing.assert_allclose(normals, [[0, -1, 0]] * 3 + [[0, 0, 1]], atol=1e-12)


def test_a_bad_normal_on_a_vertex_no_face_uses_is_harmless(tmp_path):
    # trimesh's exporter writes zero normals for such vertices; a NaN there must not survive.
    rows = "0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n9 9 9 0 0 0\n"
    ply = _ascii_ply(rows, normals=("nx", "ny", "nz")).replace("vertex 3", "vertex 4")
    _write(tmp_path / "mesh.ply", ply)
    _write(tmp_path / "scene.json", _valid())
    np.testing.assert_array_equal(load_scene(tmp_path / "scene.json").vertex_normals[3], [0, 0, 1])
    _write(tmp_path / "mesh.ply", ply.replace("9 9 9 0 0 0", "9 9 9 nan 0 0"))
    np.testing.assert_array_equal(load_scene(tmp_path / "scene.json").vertex_normals[3], [0, 0, 1])


def test_a_mesh_given_in_memory_is_used_and_checked(tmp_path):
    scene = scene_from_dict(_valid(), tmp_path, mesh=_sphere())  # no file needed
    assert len(scene.mesh.faces) == 80
    empty = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int))
    with pytest.raises(InvlightError, match="^scene.json: mesh: 'mesh.ply' has no faces"):
        scene_from_dict(_valid(), tmp_path, mesh=empty)


# --- free groups -----------------------------------------------------------------------------


def test_check_free_accepts_every_group_of_every_light():
    names = [f"material.{f}" for f in FREE_FIELDS["material"]]
    names += [f"lights.{i}.{f}" for i in range(3) for f in FREE_FIELDS["lights"]]
    names += ["light_model.ambient"]
    assert check_free(names, 3) == tuple(names)
    assert check_free([], 0) == ()


def test_check_free_names_its_source():
    with pytest.raises(InvlightError, match=r"^--free\[1\]: 'lights.0.diffuse' names light 0 "):
        check_free(["material.diffuse", "lights.0.diffuse"], 0, source="--free")
    with pytest.raises(InvlightError, match=r"but the scene has 1 light$"):
        check_free(["lights.1.diffuse"], 1)


# --- images ----------------------------------------------------------------------------------


def test_load_images_reads_each_view_and_checks_its_size(image_set):
    path = image_set / "scene.json"
    _write(path, _valid())
    scene = load_scene(path)
    write_image(scene.image_path(0), np.full((24, 32, 3), 0.25, np.float32))
    write_image(scene.image_path(1), np.full((16, 16, 3), 0.5, np.float32), encoding="srgb")
    first, second = load_images(scene)
    assert first.shape == (24, 32, 3) and second.shape == (16, 16, 3)
    np.testing.assert_allclose(second, 0.5, atol=0.01)  # decoded back from sRGB

    write_image(scene.image_path(1), np.zeros((16, 20, 3), np.float32))
    with pytest.raises(InvlightError) as info:
        load_images(scene)
    assert str(scene.image_path(1)) in str(info.value) and "16x16" in str(info.value)


def test_load_images_names_a_missing_image(image_set):
    _write(image_set / "scene.json", _valid())
    scene = load_scene(image_set / "scene.json")
    with pytest.raises(InvlightError, match="000.exr: no such file"):
        load_images(scene)
