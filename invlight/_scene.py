"""Scenes: what scene.json holds (docs/scene-format.md), loaded, validated and written back.

A scene is a mesh, its material, lights in world space, a light model, and views (an image
with the camera that took it).  `load_scene` reads scene.json and the mesh it names and
checks every value: the first problem found raises an InvlightError whose message reads
``"<file>: <JSON path>: <what was wrong>"``, e.g.
``"sets/a/scene.json: lights[0].spot_cutoff: must lie in [0, 90] or be 180; got 120.0"``.
Unknown keys are errors, so that a misspelt field is never silently replaced by its default.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from collections import Counter
from pathlib import Path, PurePath, PureWindowsPath
from typing import TYPE_CHECKING, NoReturn

import numpy as np

from ._cache import cached_arrays
from ._camera import check_matrix, check_rotation
from ._errors import InvlightError
from ._image import (
    _ENCODINGS,
    CHANNELS,
    IMAGE_EXTENSIONS,
    JPEG_EXTENSIONS,
    read_image,
    write_atomically,
)
from ._mesh import Mesh, import_trimesh
from ._records import MAX_MAGNITUDE, Light, LightModel, Material

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "FORMAT",
    "FREE_FIELDS",
    "SHADINGS",
    "Scene",
    "View",
    "check_free",
    "load_images",
    "load_scene",
    "save_scene",
    "scene_file",
    "scene_from_dict",
    "scene_to_dict",
]

FORMAT = "invlight.scene/1"
SHADINGS = ("fragment", "vertex")
MAX_IMAGE_SIDE = 16384  # larger than any camera; a bigger number is a typo or a unit mix-up
# Farther from the origin than any mesh in any unit; beyond, squared distances overflow
# float32 and, from about 1e154, float64 (ray casting squares coordinates too).  Every other
# number of a scene (colours, attenuation, light positions, matrix entries) has the same
# bound, the records' MAX_MAGNITUDE, checked here entry by entry so that the error names it.
MAX_COORDINATE = MAX_MAGNITUDE

# Parameter groups a fit may free, by kind: `material.<field>`, `lights.<i>.<field>`,
# `light_model.<field>`.
FREE_FIELDS: dict[str, tuple[str, ...]] = {
    "material": ("emission", "ambient", "diffuse", "specular", "shininess"),
    "lights": (
        "ambient",
        "diffuse",
        "specular",
        "attenuation",
        "spot_cutoff",
        "spot_exponent",
        "position",
        "spot_direction",
    ),
    "light_model": ("ambient",),
}

# The numeric fields of the records, in scene.json's order: name -> vector length (0: scalar).
_MATERIAL_SIZES = {"emission": 3, "ambient": 3, "diffuse": 3, "specular": 3, "shininess": 0}
_LIGHT_SIZES = {
    "position": 4,
    "ambient": 3,
    "diffuse": 3,
    "specular": 3,
    "spot_direction": 3,
    "spot_exponent": 0,
    "spot_cutoff": 0,
    "attenuation": 3,
}
_LIGHT_MODEL_FLAGS = ("local_viewer", "clamp", "orthographic_unattenuated")


# --- the records ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One image and its camera.  `image` is relative to the scene's folder; `view` maps
    world to eye space and `projection` is an OpenGL clip matrix, both (4, 4) row-major.
    `channels` is "rgb" (colour) or "gray" (the file holds one gray channel)."""

    image: str
    width: int
    height: int
    view: np.ndarray
    projection: np.ndarray
    encoding: str = "linear"
    channels: str = "rgb"

    def __post_init__(self):
        for name in ("view", "projection"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Everything scene.json describes, with the mesh loaded.

    `mesh` is a `Mesh` (vertex and face arrays; a trimesh.Trimesh given is taken as its
    arrays).  `lights` hold world-space positions and spot directions.  `vertex_normals`
    are unit (V, 3) float64: the file's own when it has them, else computed by trimesh.  Relative
    paths (`mesh_path`, each view's `image`) resolve against `root`, the folder of
    scene.json (the working directory when None).
    """

    mesh: Mesh
    vertex_normals: np.ndarray
    material: Material
    lights: tuple[Light, ...]
    light_model: LightModel
    views: tuple[View, ...]
    shading: str = "fragment"
    free: tuple[str, ...] = ()
    mesh_path: str = "mesh.ply"
    root: Path | None = None

    def __post_init__(self):
        # Sequences become tuples so that a frozen Scene cannot change behind a fit's back.
        for name in ("lights", "views", "free"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "mesh", Mesh.of(self.mesh))
        normals = np.asarray(self.vertex_normals, dtype=np.float64)
        if normals.shape != np.shape(self.mesh.vertices):
            raise InvlightError(
                f"Scene.vertex_normals: must have the mesh's shape "
                f"{np.shape(self.mesh.vertices)}; got {normals.shape}"
            )
        object.__setattr__(self, "vertex_normals", normals)

    def replace(self, **changes) -> Scene:
        """A copy with the given fields replaced (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)

    def image_path(self, i: int) -> Path:
        """Where view `i`'s image file is."""
        return (self.root or Path()) / self.views[i].image


# --- reading JSON values with their location -------------------------------------------------


class _JsonObject(dict):
    """A JSON object that remembers which keys appeared more than once (json keeps the last)."""

    duplicates: tuple[str, ...] = ()

    @classmethod
    def from_pairs(cls, pairs):
        obj = cls(pairs)
        obj.duplicates = tuple(k for k, n in Counter(k for k, _ in pairs).items() if n > 1)
        return obj


def _describe(value) -> str:
    """A short description of a JSON value for error messages ('high', true, a list of 3)."""
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    text = repr(value) if isinstance(value, str) else json.dumps(value)
    return text if len(text) <= 60 else text[:56] + " ..."


def _one_of(choices) -> str:
    quoted = [repr(c) for c in choices]
    return quoted[0] if len(quoted) == 1 else "one of " + ", ".join(quoted)


class _Reader:
    """A JSON value, the file it came from and its JSON path (``views[2].projection``).

    Every check on the input goes through one of these methods, so every error message has
    the same shape and names where the bad value is.
    """

    def __init__(self, value, file: str | None, path: str = ""):
        self.value, self.file, self.path = value, file, path

    @property
    def where(self) -> str:
        return ": ".join(part for part in (self.file, self.path) if part)

    def fail(self, what: str) -> NoReturn:
        raise InvlightError(f"{self.where}: {what}" if self.where else what)

    def at(self, key: str | int) -> _Reader:
        if isinstance(key, int):
            return _Reader(self.value[key], self.file, f"{self.path}[{key}]")
        return _Reader(self.value[key], self.file, f"{self.path}.{key}" if self.path else key)

    def fields(self, required=(), optional=()) -> dict[str, _Reader]:
        """The members of a JSON object that may hold only these keys."""
        if not isinstance(self.value, dict):
            self.fail(f"must be a JSON object; got {_describe(self.value)}")
        allowed = (*required, *optional)
        for key in getattr(self.value, "duplicates", ()):
            self.fail(f"key {key!r} appears more than once")
        for key in self.value:
            if key not in allowed:
                self.fail(_unknown(f"key {key!r}", key, allowed, "allowed keys are"))
        for key in required:
            if key not in self.value:
                self.fail(f"missing required key {key!r}")
        return {key: self.at(key) for key in self.value}

    def items(self, what: str = "a list") -> list[_Reader]:
        if not isinstance(self.value, list):
            self.fail(f"must be {what}; got {_describe(self.value)}")
        return [self.at(i) for i in range(len(self.value))]

    def number(self) -> float:
        v = self.value
        # Python's bool is an int, but JSON's true is not a number: `"shininess": true` is a
        # mistake, not 1.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(f"must be a number; got {_describe(v)}")
        try:
            x = float(v)
        except OverflowError:  # an integer literal with hundreds of digits
            x = math.inf
        # json accepts NaN, Infinity and 1e999 (which reads as inf); GL values never are.
        if not math.isfinite(x):
            self.fail(f"must be a finite number; got {_describe(v)}")
        return x

    def bounded(self) -> float:
        """A number within +-MAX_MAGNITUDE: a value of the model (a colour, a coordinate, a
        matrix entry), which is squared somewhere on its way through float32."""
        x = self.number()
        if abs(x) > MAX_MAGNITUDE:
            self.fail(
                f"must lie within +-{MAX_MAGNITUDE:g} (larger values overflow float32 once "
                f"squared); got {_describe(self.value)}"
            )
        return x

    def integer(self, lo: int, hi: int) -> int:
        x = self.number()
        if not (x.is_integer() and lo <= x <= hi):
            self.fail(f"must be a whole number in [{lo}, {hi}]; got {_describe(self.value)}")
        return int(x)

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            self.fail(f"must be true or false; got {_describe(self.value)}")
        return self.value

    def string(self, choices=None) -> str:
        if not isinstance(self.value, str):
            self.fail(f"must be a string; got {_describe(self.value)}")
        if choices is not None and self.value not in choices:
            self.fail(f"must be {_one_of(choices)}; got {_describe(self.value)}")
        return self.value

    def vector(self, n: int) -> np.ndarray:
        """A list of n numbers, each within +-MAX_MAGNITUDE (see `bounded`)."""
        if not (isinstance(self.value, list) and len(self.value) == n):
            self.fail(f"must be a list of {n} numbers; got {_describe(self.value)}")
        return np.array([item.bounded() for item in self.items()], dtype=np.float64)

    def matrix(self) -> np.ndarray:
        """A (4, 4) invertible matrix, written as a list of 4 rows."""
        v = self.value
        if not (isinstance(v, list) and len(v) == 4):
            got = f"{len(v)} rows" if isinstance(v, list) else _describe(v)
            self.fail(f"must be a 4x4 matrix of numbers (a list of 4 rows); got {got}")
        rows = np.stack([row.vector(4) for row in self.items()])
        return check_matrix(rows, self.where)  # the entries are fine: this checks invertibility

    def relative_path(self, extensions=None) -> str:
        """A path relative to the scene's folder (an image set must be movable as a whole)."""
        text = self.string()
        if not text or "\0" in text:
            self.fail(f"must be a file name; got {_describe(text)}")
        if PurePath(text).is_absolute() or PureWindowsPath(text).is_absolute():
            self.fail(f"must be a path relative to the scene's folder; got {_describe(text)}")
        if extensions is not None and PurePath(text).suffix.lower() not in extensions:
            self.fail(f"must name a {', '.join(extensions)} file; got {_describe(text)}")
        return text


def _unknown(what: str, name: str, allowed, listing: str, candidates=None) -> str:
    guess = difflib.get_close_matches(name, candidates or allowed, n=1)
    hint = f"; did you mean {guess[0]!r}?" if guess else ""
    return f"unknown {what}; {listing} {', '.join(allowed)}{hint}"


# --- scene.json -> Scene ------------------------------------------------------------------


def scene_file(path) -> Path:
    """SCENE.json, or an image set's folder holding one: the scene file to load."""
    path = Path(path)
    try:
        return path / "scene.json" if (path / "scene.json").is_file() else path
    except OSError:  # e.g. a name too long: load_scene reports it
        return path


def load_scene(path) -> Scene:
    """Read and validate scene.json at `path` and the mesh it names.

    Raises InvlightError ("<file>: <JSON path>: <problem>") for the first problem found.
    Image files are not read here (`invlight render` writes them); see `load_images`.
    """
    path = Path(path)
    data = _parse_json(path, _Reader(None, str(path)))
    return scene_from_dict(data, path.absolute().parent, str(path))


def _parse_json(path: Path, r: _Reader):
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        r.fail("no such file")
    except IsADirectoryError:
        r.fail("is a directory, not a scene file")
    except OSError as e:
        r.fail(f"cannot read ({e.strerror or e})")
    if not raw.strip():
        r.fail("file is empty")
    try:
        text = raw.decode("utf-8-sig")  # JSON is UTF-8 (RFC 8259); a BOM is tolerated
    except UnicodeDecodeError as e:
        r.fail(f"is not UTF-8 text (byte {e.start}); is this a scene.json?")
    try:
        return json.loads(text, object_pairs_hook=_JsonObject.from_pairs)
    except json.JSONDecodeError as e:
        r.fail(f"line {e.lineno} column {e.colno}: invalid JSON ({e.msg})")
    except RecursionError:
        r.fail("invalid JSON (nested too deeply)")
    except ValueError as e:  # e.g. an integer with more digits than Python converts
        r.fail(f"invalid JSON ({e})")


def scene_from_dict(
    data: dict, root: Path | None, source: str = "scene.json", mesh: trimesh.Trimesh | None = None
) -> Scene:
    """Validate parsed scene.json `data` and build its Scene.

    `root` is the folder relative paths resolve against; `source` names the data in error
    messages.  When `mesh` is given it is used (and checked) instead of reading the file.
    """
    r = _Reader(data, source)
    f = r.fields(
        required=("format", "mesh", "views"),
        optional=("shading", "light_model", "material", "lights", "free"),
    )
    f["format"].string((FORMAT,))
    mesh_path = f["mesh"].relative_path()
    # Omitted sections and fields take GL's defaults (the records' own); lights may be [].
    shading = f["shading"].string(SHADINGS) if "shading" in f else "fragment"
    light_model = _optional(f, "light_model", _light_model, LightModel)
    material = _optional(f, "material", _material, Material)
    lights = _optional(f, "lights", lambda r: tuple(_light(x) for x in r.items()), tuple)
    views = _views(f["views"])
    free = _free_groups(f["free"], len(lights)) if "free" in f else ()
    # The mesh comes last: it is the slow part, and a broken scene.json is reported first.
    root = None if root is None else Path(root)
    mesh, normals = _load_mesh(f["mesh"], (root or Path()) / mesh_path, mesh)
    return Scene(
        mesh, normals, material, lights, light_model, views, shading, free, mesh_path, root
    )


def _optional(fields: dict[str, _Reader], key: str, parse, default):
    return parse(fields[key]) if key in fields else default()


def _record(r: _Reader, cls, values: dict):
    """Build a record, turning its range errors into errors at the matching JSON path."""
    try:
        return cls(**values)
    except ValueError as e:
        # The records say "`Light.spot_cutoff` must lie in ...": the field name maps to the
        # JSON path (lights[0].spot_cutoff), and the rest of the message is kept as is.
        match = re.match(r"`\w+\.(\w+)`:? (.*)", str(e), re.DOTALL)
        if match is None or match[1] not in values:
            r.fail(str(e))
        r.at(match[1]).fail(match[2])


def _numeric_record(r: _Reader, cls, sizes: dict[str, int]):
    fields = r.fields(optional=tuple(sizes))
    values = {k: f.vector(sizes[k]) if sizes[k] else f.number() for k, f in fields.items()}
    return _record(r, cls, values)


def _material(r: _Reader) -> Material:
    return _numeric_record(r, Material, _MATERIAL_SIZES)


def _light(r: _Reader) -> Light:
    light = _numeric_record(r, Light, _LIGHT_SIZES)
    position = np.asarray(light.position)
    # A directional light shines along its xyz; with xyz = 0 it has no direction (GL would
    # divide by zero), which the record alone does not rule out.
    if position[3] == 0 and not position[:3].any():
        r.at("position").fail("a directional light (w = 0) needs a non-zero x, y or z")
    return light


def _light_model(r: _Reader) -> LightModel:
    fields = r.fields(optional=("ambient", *_LIGHT_MODEL_FLAGS))
    values = {k: f.boolean() if k in _LIGHT_MODEL_FLAGS else f.vector(3) for k, f in fields.items()}
    return _record(r, LightModel, values)


def _views(r: _Reader) -> tuple[View, ...]:
    items = r.items("a list of views")
    if not items:
        r.fail("must list at least one view")
    return tuple(_view(item) for item in items)


def _view(r: _Reader) -> View:
    f = r.fields(
        required=("image", "width", "height", "view", "projection"),
        optional=("encoding", "channels"),
    )
    view = f["view"].matrix()
    # Lights and normals move to eye space with this matrix, as with GL's modelview; a
    # projective bottom row would make "eye space" meaningless for lighting.
    if not np.allclose(view[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-12):
        f["view"].fail(f"bottom row must be [0, 0, 0, 1] (an affine map); got {view[3].tolist()}")
    # A camera's world-to-eye map is a rotation and a translation: a reflection, scale or
    # shear is a convention mistake (flipped axes, a negated or camera-to-world matrix).
    check_rotation(view, f["view"].where)
    image = f["image"].relative_path(IMAGE_EXTENSIONS)
    # JPEG files are sRGB unless the view says otherwise; every other format is linear.
    default = "srgb" if PurePath(image).suffix.lower() in JPEG_EXTENSIONS else "linear"
    return View(
        image=image,
        width=f["width"].integer(1, MAX_IMAGE_SIDE),
        height=f["height"].integer(1, MAX_IMAGE_SIDE),
        view=view,
        projection=f["projection"].matrix(),
        encoding=f["encoding"].string(_ENCODINGS) if "encoding" in f else default,
        channels=f["channels"].string(CHANNELS) if "channels" in f else "rgb",
    )


# --- free parameter groups -----------------------------------------------------------------

# A light's index in a group name, written as a JSON array index is (no sign, no leading 0).
_LIGHT_INDEX = re.compile(r"lights\.(0|[1-9][0-9]*)\.")


def check_free(names, n_lights: int, source: str = "free") -> tuple[str, ...]:
    """Check names of free parameter groups against FREE_FIELDS and a scene of `n_lights`.

    Returns them as a tuple; raises InvlightError naming ``<source>[i]`` otherwise.
    """
    return _free_groups(_Reader(list(names), None, source), n_lights)


def _free_groups(r: _Reader, n_lights: int) -> tuple[str, ...]:
    names = [_free_group(item, n_lights) for item in r.items("a list of parameter groups")]
    for i, name in enumerate(names):
        if name in names[:i]:
            r.at(i).fail(f"{name!r} appears more than once")
    return tuple(names)


def _free_group(r: _Reader, n_lights: int) -> str:
    name = r.string()
    index = _LIGHT_INDEX.match(name)
    generic = f"lights.<i>.{name[index.end() :]}" if index else name
    groups = _all_groups()
    if generic not in groups:
        # Suggest names with this light's index, as the user would write them.
        candidates = [g.replace("<i>", index[1]) for g in groups] if index else groups
        r.fail(_unknown(f"parameter group {name!r}", name, groups, "expected one of", candidates))
    if index and int(index[1]) >= n_lights:
        plural = "light" if n_lights == 1 else "lights"
        r.fail(f"{name!r} names light {index[1]} but the scene has {n_lights} {plural}")
    return name


def _all_groups() -> list[str]:
    index = {"lights": ".<i>"}
    return [f"{kind}{index.get(kind, '')}.{f}" for kind, fs in FREE_FIELDS.items() for f in fs]


# --- the mesh --------------------------------------------------------------------------------


def _load_mesh(r: _Reader, path: Path, mesh: trimesh.Trimesh | None):
    """The mesh (read from `path` unless given) and its unit vertex normals, checked.  A
    file's are kept in the cache while it is on (`cached_arrays`), by its bytes."""
    name = r.value
    if mesh is not None:
        mesh = mesh.trimesh if isinstance(mesh, Mesh) else mesh
        _check_mesh(r, name, mesh)
        return Mesh.of(mesh), _vertex_normals(r, name, mesh)
    if not path.is_file():
        what = "not a file" if path.exists() else "no such file"
        r.fail(f"cannot read {name!r}: {what} ({path})")

    def read():
        mesh = _read_mesh(r, path)
        _check_mesh(r, name, mesh)
        normals = _vertex_normals(r, name, mesh)
        return {"vertices": mesh.vertices, "faces": mesh.faces, "normals": normals}

    if path.suffix.lower() in _ONE_FILE_FORMATS:
        try:
            data = path.read_bytes()
        except OSError as e:
            r.fail(f"cannot read {name!r}: {e.strerror or e} ({path})")
        arrays = cached_arrays("meshes", [path.suffix.lower().encode(), data], read)
    else:  # (a .gltf's buffers, say, are files of their own: not keyed by these bytes)
        arrays = read()
    return Mesh(arrays["vertices"], arrays["faces"]), np.asarray(arrays["normals"])


# Mesh formats whose file holds the whole geometry: kept in the cache by the file's bytes.
_ONE_FILE_FORMATS = (".ply", ".stl", ".obj", ".off", ".glb")


def _read_mesh(r: _Reader, path: Path) -> trimesh.Trimesh:
    trimesh = import_trimesh()
    try:
        loaded = trimesh.load_scene(str(path), process=False)
        return _single_mesh(loaded) or loaded.to_mesh()
    except Exception as e:  # trimesh's readers fail in many ways: ValueError, IndexError, ...
        r.fail(
            f"cannot read {r.value!r}: corrupt, truncated or not a mesh format "
            f"({type(e).__name__}: {e})"
        )


def _single_mesh(loaded: trimesh.Scene) -> trimesh.Trimesh | None:
    import trimesh

    # Scene.to_mesh() (what trimesh.load(force="mesh") does) bakes node transforms into
    # copies, and Trimesh.copy() forgets the normals read from the file.  A file with one
    # untransformed mesh (any PLY, STL, OFF, most OBJ) is therefore taken as loaded.
    nodes = loaded.graph.nodes_geometry
    if len(nodes) != 1:
        return None
    transform, key = loaded.graph[nodes[0]]
    geometry = loaded.geometry[key]
    if isinstance(geometry, trimesh.Trimesh) and np.array_equal(transform, np.eye(4)):
        return geometry
    return None


def _check_mesh(r: _Reader, name: str, mesh: trimesh.Trimesh) -> None:
    short = _ply_short_element(mesh)
    if short:
        r.fail(f"{name!r} is truncated: {short}")
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(faces) == 0:
        r.fail(f"{name!r} has no faces")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        r.fail(f"{name!r}: vertex {i} is not finite: {vertices[i].tolist()}")
    far = np.abs(vertices).max(axis=1) > MAX_COORDINATE
    if far.any():
        i = int(np.argmax(far))
        r.fail(
            f"{name!r}: vertex {i} is {vertices[i].tolist()}; coordinates must lie within "
            f"+-{MAX_COORDINATE:g}"
        )
    # trimesh does not check face indices; an index past the end would fail much later.
    outside = faces[(faces < 0) | (faces >= len(vertices))]
    if outside.size:
        r.fail(f"{name!r}: a face uses vertex {outside[0]} but the mesh has {len(vertices)}")


def _ply_raw(mesh: trimesh.Trimesh) -> dict:
    return mesh.metadata.get("_ply_raw") or {}


def _ply_short_element(mesh: trimesh.Trimesh) -> str | None:
    # trimesh reads an ASCII PLY cut short without complaint, keeping the rows that are
    # there; the header's counts say how many there should have been.
    for element, info in _ply_raw(mesh).items():
        data = info.get("data")
        columns = data.values() if isinstance(data, dict) else [data]
        for column in columns:
            if column is not None and len(column) != info["length"]:
                return (
                    f"the header declares {info['length']} {element!r} rows, it has {len(column)}"
                )
    return None


def _vertex_normals(r: _Reader, name: str, mesh: trimesh.Trimesh) -> np.ndarray:
    properties = _ply_raw(mesh).get("vertex", {}).get("properties", {})
    present = [c for c in ("nx", "ny", "nz") if c in properties]
    if 0 < len(present) < 3:
        r.fail(f"{name!r} has vertex normals with only {', '.join(present)} (needs nx, ny, nz)")
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[np.asarray(mesh.faces).ravel()] = True
    # trimesh keeps a file's normals and computes them otherwise (area-weighted), so the
    # file had its own where they differ from the computed ones; only those are checked
    # (a vertex that only degenerate faces use has a computed normal of 0).  A PLY's
    # header says whether it has them.
    import trimesh

    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    if not present and np.array_equal(
        normals,
        trimesh.geometry.weighted_vertex_normals(
            len(mesh.vertices), mesh.faces, mesh.face_normals, mesh.face_angles
        ),
    ):
        return _unit_rows(normals, used)
    bad = used & ~(np.isfinite(normals).all(axis=1) & normals.any(axis=1))
    if bad.any():
        i = int(np.argmax(bad))
        r.fail(f"{name!r}: the normal of vertex {i} is zero or not finite: {normals[i].tolist()}")
    return _unit_rows(normals, used)


def _unit_rows(normals, used) -> np.ndarray:
    """Unit rows; (0, 0, 1) for vertices no face uses, and for those only degenerate ones use.

    No pixel ever interpolates those vertices, so any unit vector will do, but they must be
    finite: per-vertex shading evaluates every vertex, and one NaN would poison gradients.
    """
    normals = np.where(used[:, None], np.asarray(normals, dtype=np.float64), 0.0)
    # Divided by its largest component first, a file's normal of 1e200 (finite, but its
    # square is not) or of 1e-200 (whose square is 0) has a length, as (1, 0, 0) has.
    largest = np.max(np.abs(normals), axis=1, keepdims=True)
    normals = normals / np.where(largest > 0.0, largest, 1.0)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    safe = np.where(length > 0.0, length, 1.0)
    return np.where(length > 0.0, normals / safe, np.array([0.0, 0.0, 1.0]))


# --- Scene -> scene.json -------------------------------------------------------------------


def scene_to_dict(scene: Scene) -> dict:
    """The scene as scene.json holds it: plain lists, floats, ints, strings and bools."""
    return {
        "format": FORMAT,
        "mesh": scene.mesh_path,
        "shading": scene.shading,
        "light_model": {
            "ambient": _floats(scene.light_model.ambient),
            **{k: bool(getattr(scene.light_model, k)) for k in _LIGHT_MODEL_FLAGS},
        },
        "material": {k: _floats(getattr(scene.material, k)) for k in _MATERIAL_SIZES},
        "lights": [{k: _floats(getattr(light, k)) for k in _LIGHT_SIZES} for light in scene.lights],
        "views": [_view_dict(v) for v in scene.views],
        "free": list(scene.free),
    }


def _floats(x):
    return np.asarray(x, dtype=np.float64).tolist()  # Python floats, even from JAX or float32


def _view_dict(v: View) -> dict:
    d = {
        "image": v.image,
        "width": int(v.width),
        "height": int(v.height),
        "view": _floats(v.view),
        "projection": _floats(v.projection),
        "encoding": v.encoding,
    }
    if v.channels != "rgb":
        d["channels"] = v.channels
    return d


def save_scene(scene: Scene, path, *, write_mesh: bool = True) -> None:
    """Write `scene` as scene.json at `path` and, when `write_mesh`, its mesh as PLY.

    The scene is validated first, exactly as `load_scene` would, so a file that cannot be
    read back is never written.  Both files are replaced atomically, the mesh first.
    """
    import trimesh

    path = Path(path)
    data = scene_to_dict(scene)
    # Checked with the normals as they will be read back (from the file written here).
    mesh = trimesh.Trimesh(
        scene.mesh.vertices, scene.mesh.faces, vertex_normals=scene.vertex_normals, process=False
    )
    scene_from_dict(data, path.parent, str(path), mesh=mesh)
    if write_mesh:
        mesh_file = path.parent / scene.mesh_path
        if mesh_file.suffix.lower() != ".ply":
            raise InvlightError(f"{mesh_file}: the mesh is written as PLY; name it *.ply")
        ply = _ply_bytes(scene.mesh.vertices, scene.mesh.faces, scene.vertex_normals)
        write_atomically(mesh_file, lambda tmp: tmp.write_bytes(ply))
    text = _to_json(data) + "\n"
    write_atomically(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _ply_bytes(vertices, faces, normals) -> bytes:
    """A binary PLY of a triangle mesh with vertex normals.

    trimesh's exporter stores float32; doubles keep the vertices and normals exactly, so a
    saved scene reloads with the very geometry it was rendered with.
    """
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    vertex = np.empty(len(vertices), dtype=[("position", "<f8", 3), ("normal", "<f8", 3)])
    vertex["position"], vertex["normal"] = vertices, normals
    face = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", 3)])
    face["count"], face["index"] = 3, faces
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by invlight",
        f"element vertex {len(vertex)}",
        *(f"property double {c}" for c in ("x", "y", "z", "nx", "ny", "nz")),
        f"element face {len(face)}",
        "property list uchar int vertex_indices",
        "end_header\n",
    ]
    return "\n".join(header).encode("ascii") + vertex.tobytes() + face.tobytes()


def _to_json(value, indent: str = "") -> str:
    """JSON text with two-space indents, lists of numbers on one line (a matrix row each)."""
    inner = indent + "  "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(k)}: {_to_json(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        items = [inner + _to_json(v, inner) for v in value]
        return "[\n" + ",\n".join(items) + f"\n{indent}]"
    return json.dumps(value, allow_nan=False)


# --- images --------------------------------------------------------------------------------


def load_images(scene: Scene, *, alpha: bool = True) -> list[np.ndarray]:
    """Each view's image as float32 linear RGB (H, W, 3), its size checked against the view.

    With `alpha` (the default) an image whose file has an alpha channel is RGBA (H, W, 4):
    alpha is its coverage mask, and a fit leaves out the pixels whose alpha is 0.
    """
    return [
        read_image(
            scene.image_path(i),
            encoding=v.encoding,
            size=(v.width, v.height),
            channels=v.channels,
            alpha=alpha,
        )
        for i, v in enumerate(scene.views)
    ]
