"""Rendering figures (not a test): G-buffer time, jitted render time in both modes, and
Mesa's fixed-function render of the same views as the peer.

    python benchmarks/render_bench.py
"""

import os
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import invlight  # noqa: E402
from invlight import Light, LightModel, Material, look_at, orbit, perspective  # noqa: E402

gbuffers, prepare, render = invlight.gbuffers, invlight.prepare, invlight.render


def median_time(f, repeats=5):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    big = trimesh.creation.uv_sphere(count=[158, 158])  # ~99k triangles
    view, proj = look_at((0, 0, 3), (0, 0, 0)), perspective(45, 1, 0.5, 10)
    one = SimpleNamespace(mesh=big, vertex_normals=np.asarray(big.vertex_normals),
                          views=[SimpleNamespace(view=view, projection=proj, width=512,
                                                 height=512)])  # fmt: skip
    gbuffers(one)  # builds embree's index once
    t = median_time(lambda: gbuffers(one))
    print(f"G-buffer, 512x512 view, {len(big.faces)} triangles: {t * 1e3:.0f} ms (target < 500)")

    mesh = trimesh.creation.icosphere(subdivisions=5)  # 20k faces
    lights = (Light(position=(1.5, 2.0, 2.5, 1.0), spot_direction=(-1.5, -2.0, -2.5),
                    spot_cutoff=25.0, spot_exponent=6.0, attenuation=(0.6, 0.15, 0.05)),
              Light(position=(-1.0, 1.0, 1.0, 0.0), diffuse=(0.3, 0.3, 0.6)))
    material = Material(diffuse=(0.7, 0.6, 0.5), specular=(0.5, 0.5, 0.5), shininess=24.0)
    model = LightModel(local_viewer=True)
    views = tuple(SimpleNamespace(view=v, projection=perspective(40, 1, 0.5, 10), width=256,
                                  height=256) for v in orbit(8, (0, 0, 0), 3.5))
    scene = SimpleNamespace(mesh=mesh, vertex_normals=np.asarray(mesh.vertex_normals),
                            material=material, lights=lights, light_model=model,
                            views=views, shading="fragment")
    t = time.perf_counter()
    gbs = gbuffers(scene)
    print(f"G-buffers, 8 views at 256x256, {len(mesh.faces)} faces: "
          f"{(time.perf_counter() - t) * 1e3:.0f} ms")
    for mode in ("fragment", "vertex"):
        frames = prepare(scene, mode, np.float32, gbs)
        t = time.perf_counter()
        render(scene, gbufs=gbs, frames=frames)
        first = time.perf_counter() - t
        t = median_time(lambda: render(scene, gbufs=gbs, frames=frames))
        print(f"render {mode:8s} 8 x 256x256: {t * 1e3:.1f} ms after compiling "
              f"({first:.2f} s first call; target < 50 ms)")
    try:
        import mesa_gl

        ok, why = mesa_gl.available()
        if not ok:
            raise RuntimeError(why)
        total = 0.0
        for v in views:
            _, s = mesa_gl.render_timed(mesh.vertices, scene.vertex_normals, mesh.faces,
                                        v.view, v.projection, 256, 256, material, lights, model)
            total += s
        print(f"Mesa (llvmpipe) fixed-function render of the same 8 views: {total * 1e3:.1f} ms")
    except Exception as e:  # the peer is optional
        print(f"Mesa peer unavailable: {e}")


if __name__ == "__main__":
    main()
