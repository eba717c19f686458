"""Throughput of `invlight.shade`, in point-light evaluations per second (N points x L lights / s).

Headline: the general path, with every record passed to `jax.jit` as an argument (traced), so
no term is specialised away.  One extra row shows the specialised path of a simple scene
(records closed over as constants).  Compile time (trace + lower + compile) is reported
separately from the median of repeated runs (at least 5; more while they fit in ~1.5 s).

    python benchmarks/shade_throughput.py [--quick] [--json PATH]
"""

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import invlight

jax.config.update("jax_enable_x64", True)  # both float32 and float64 rows

GENERAL = (
    "general path (records traced): positional spotlights with attenuation (1, 0.05, 0.01), "
    "spot exponent 8, cutoff 40-60 deg; material with emission, ambient, diffuse, specular, "
    "shininess 32; LightModel() (infinite viewer, clamp)"
)
SIMPLE = "specialised path (records concrete): one directional light, no specular"
BUDGET_S = 1.5  # target wall time of the timed repeats of one cell
MIN_REPEATS = 5
TARGET = 40.0  # M point-lights/s, float32, 1e6 points, 1 light, general path (the issue's)


def points(n, dtype, seed=0):
    """`n` points in front of the eye (z in [-6, -2]) with unit normals facing it."""
    rng = np.random.default_rng(seed)
    P = rng.uniform((-2, -2, -6), (2, 2, -2), (n, 3))
    N = rng.normal((0, 0, 1), 0.5, (n, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    return jnp.asarray(P, dtype), jnp.asarray(N, dtype)


def general_scene(n_lights):
    material = invlight.Material(
        emission=(0.02, 0.02, 0.02),
        ambient=(0.2, 0.2, 0.2),
        diffuse=(0.7, 0.5, 0.3),
        specular=(0.5, 0.5, 0.5),
        shininess=32.0,
    )
    lights = []
    for i in range(n_lights):
        a = 2 * np.pi * i / n_lights
        xyz = (3 * np.cos(a), 3 * np.sin(a), 1.0)
        lights.append(
            invlight.Light(
                position=(*xyz, 1.0),
                ambient=(0.05, 0.05, 0.05),
                diffuse=(0.8, 0.8, 0.8),
                specular=(1.0, 1.0, 1.0),
                spot_direction=tuple(-np.asarray(xyz) + (0, 0, -4)),
                spot_exponent=8.0,
                spot_cutoff=40.0 + 20.0 * i / max(n_lights - 1, 1),
                attenuation=(1.0, 0.05, 0.01),
            )
        )
    return material, lights, invlight.LightModel()


def simple_scene():
    light = invlight.Light(position=(0.3, 0.4, 1.0, 0.0))
    return invlight.Material(), [light], invlight.LightModel()


def cast(tree, dtype):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), tree)


def measure(fn, args, budget_s=BUDGET_S):
    """(compile s, median run s, repeats) of `jax.jit(fn)` on `args`."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))  # warm-up, also sizes the repeats
    first = time.perf_counter() - t0
    repeats = max(MIN_REPEATS, min(200, int(budget_s / max(first, 1e-6))))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), repeats


def row(dtype, n, n_lights, path, fn, args):
    compile_s, median_s, repeats = measure(fn, args)
    return dict(
        dtype=np.dtype(dtype).name,
        points=n,
        lights=n_lights,
        path=path,
        compile_s=compile_s,
        median_ms=1e3 * median_s,
        repeats=repeats,
        mpl_per_s=n * n_lights / median_s / 1e6,
    )


def print_row(r):
    print(
        f"| {r['dtype']} | {r['points']:,} | {r['lights']} | {r['compile_s']:.2f} "
        f"| {r['median_ms']:.2f} | {r['mpl_per_s']:.1f} |",
        flush=True,
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only N = 1e5, 1e6 and L = 1, 8")
    parser.add_argument("--json", metavar="PATH", help="also write the rows to PATH as JSON")
    args = parser.parse_args()
    sizes = (10**5, 10**6) if args.quick else (10**4, 10**5, 10**6)
    light_counts = (1, 8) if args.quick else (1, 4, 8)

    machine = dict(
        cpu_count=os.cpu_count(),
        devices=[str(d) for d in jax.devices()],
        jax=jax.__version__,
        platform=platform.platform(),
        load_average=os.getloadavg(),
    )
    print(
        f"machine: os.cpu_count()={machine['cpu_count']}, jax.devices()={machine['devices']}, "
        f"jax {machine['jax']}, {machine['platform']}, "
        f"load average {' '.join(f'{x:.2f}' for x in machine['load_average'])}"
    )
    print(f"rows: {GENERAL}")
    print("| dtype | points | lights | compile s | median ms | M point-lights/s |")
    print("|---|---|---|---|---|---|")

    def traced(P, N, material, lights, model):
        return invlight.shade(P, N, material, lights, model)

    rows = []
    for dtype in (jnp.float32, jnp.float64):
        for n in sizes:
            P, N = points(n, dtype)
            for n_lights in light_counts:
                scene = cast(general_scene(n_lights), dtype)
                rows.append(row(dtype, n, n_lights, "general", traced, (P, N, *scene)))
                print_row(rows[-1])

    print(f"\ncomparison row: {SIMPLE}")
    print("| dtype | points | lights | compile s | median ms | M point-lights/s |")
    print("|---|---|---|---|---|---|")
    P, N = points(10**6, jnp.float32)
    material, lights, model = cast(simple_scene(), np.float32)
    specialised = lambda P, N: invlight.shade(P, N, material, lights, model)  # noqa: E731
    rows.append(row(jnp.float32, 10**6, 1, "specialised", specialised, (P, N)))
    print_row(rows[-1])

    key = ("float32", 10**6, 1, "general")
    (head,) = [r for r in rows if (r["dtype"], r["points"], r["lights"], r["path"]) == key]
    verdict = "met" if head["mpl_per_s"] >= TARGET else "missed"
    print(
        f"\ntarget {TARGET:g} M point-lights/s (float32, 1e6 points, 1 light, general path): "
        f"{verdict} ({head['mpl_per_s']:.1f})"
    )

    if args.json:
        with open(args.json, "w") as f:
            record = dict(machine=machine, general=GENERAL, specialised=SIMPLE, rows=rows)
            json.dump(record, f, indent=2)


if __name__ == "__main__":
    main()
