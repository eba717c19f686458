"""The `invlight` command imports trimesh without the soft dependencies invlight never
calls (`invlight._mesh.import_trimesh`): it must read every mesh format, and cast the same
rays, as the library does with trimesh imported whole."""

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import trimesh

from invlight import Light, LightModel, Material, gbuffers, load_scene
from invlight._camera import look_at, perspective
from invlight._mesh import TRIMESH_UNUSED, _hidden
from invlight._scene import Scene, View, save_scene

# The command's process, reduced to what matters here: lean imports, then scenes read and
# ray-cast; it reports what of TRIMESH_UNUSED was imported and saves what it read.
_COMMAND = """
import json, sys
import numpy as np
from invlight._imports import lean_imports
from invlight._mesh import TRIMESH_UNUSED
lean_imports()
import invlight
root, names = sys.argv[1], sys.argv[2:]
arrays = {}
for name in names:
    scene = invlight.load_scene(f"{root}/{name}.json")
    arrays[f"{name}/vertices"], arrays[f"{name}/faces"] = scene.mesh.vertices, scene.mesh.faces
    arrays[f"{name}/normals"] = scene.vertex_normals
    for field, value in vars(invlight.gbuffers(scene)[0]).items():
        arrays[f"{name}/gbuffer/{field}"] = np.asarray(value)
np.savez(f"{root}/read.npz", **arrays)
imported = sorted(m for m in TRIMESH_UNUSED if m in sys.modules)
import scipy.optimize, scipy.spatial  # (hidden only while trimesh imports)
print(json.dumps(imported))
"""


def _mesh_files(root) -> list[str]:
    """A sphere as PLY with and without normals, OBJ with and without, STL, OFF and GLB,
    each with a scene.json of its own: their names."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    view = View("images/000.exr", 24, 20, look_at((0.3, 0.5, 3.0), (0, 0, 0)),
                perspective(40.0, 1.2, 0.5, 20.0))  # fmt: skip
    scene = Scene(
        mesh=sphere,
        vertex_normals=sphere.vertex_normals,
        material=Material(diffuse=(0.6, 0.4, 0.2)),
        lights=(Light(position=(0.3, 0.4, 1.0, 0.0), diffuse=(0.9, 0.8, 0.7)),),
        light_model=LightModel(),
        views=(view,),
    )
    save_scene(scene, root / "ply.json")  # (mesh.ply, with its normals)
    files = {
        "bare_ply": ("bare.ply", trimesh.exchange.ply.export_ply(sphere, include_attributes=False)),
        "obj": ("mesh.obj", trimesh.exchange.obj.export_obj(sphere, include_normals=True)),
        "bare_obj": ("bare.obj", trimesh.exchange.obj.export_obj(sphere, include_normals=False)),
        "stl": ("mesh.stl", trimesh.exchange.stl.export_stl(sphere)),
        "off": ("mesh.off", trimesh.exchange.off.export_off(sphere)),
        "glb": ("mesh.glb", trimesh.exchange.gltf.export_glb(trimesh.Scene(sphere))),
    }
    data = json.loads((root / "ply.json").read_text())
    for name, (file, content) in files.items():
        mode = "w" if isinstance(content, str) else "wb"
        with open(root / file, mode) as f:
            f.write(content)
        (root / f"{name}.json").write_text(json.dumps({**data, "mesh": file}))
    return ["ply", *files]


def test_the_command_reads_every_mesh_format_as_the_library_does(tmp_path):
    names = _mesh_files(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-c", _COMMAND, str(tmp_path), *names],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == []  # nothing hidden was imported, yet all was read
    assert "Traceback" not in proc.stderr and "falling back" not in proc.stderr
    read = np.load(tmp_path / "read.npz")
    for name in names:  # here trimesh is imported whole (the library never hides anything)
        scene = load_scene(tmp_path / f"{name}.json")
        np.testing.assert_array_equal(read[f"{name}/vertices"], scene.mesh.vertices)
        np.testing.assert_array_equal(read[f"{name}/faces"], scene.mesh.faces)
        np.testing.assert_array_equal(read[f"{name}/normals"], scene.vertex_normals)
        for field, value in vars(gbuffers(scene)[0]).items():
            np.testing.assert_array_equal(read[f"{name}/gbuffer/{field}"], value, err_msg=name)


def test_modules_are_hidden_in_the_importing_thread_only_and_until_it_is_done():
    name = "wave"  # (a standard module nothing here imports)
    sys.modules.pop(name, None)
    other = {}

    def import_elsewhere():
        other["module"] = __import__(name)
        sys.modules.pop(name)

    with _hidden([name]):
        with pytest.raises(ModuleNotFoundError, match="hidden"):
            __import__(name)
        thread = threading.Thread(target=import_elsewhere)
        thread.start()
        thread.join()
    assert other["module"].__name__ == name
    assert __import__(name).__name__ == name


def test_trimesh_unused_names_modules_only():
    # A name here that does not exist would hide nothing (where its package is installed:
    # charset_normalizer comes with requests, which not every environment has); one of a
    # package invlight uses (scipy.sparse: trimesh's vertex normals; scipy.linalg:
    # jaxlib's LAPACK) must not be.
    import importlib.util

    assert {"networkx", "scipy.spatial"} <= set(TRIMESH_UNUSED)
    for name in TRIMESH_UNUSED:
        if importlib.util.find_spec(name.partition(".")[0]) is not None:
            assert importlib.util.find_spec(name) is not None, name
    assert not {"scipy", "scipy.sparse", "scipy.linalg"} & set(TRIMESH_UNUSED)
