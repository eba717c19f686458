"""Throughput of `invlight.shade`, in point-light evaluations per second (N points x L lights / s).

Headline (issue #11): 10^6 points, one positional spotlight with attenuation, local viewer,
every record passed to `jax.jit` as an argument (traced: the general path, nothing
specialised away), float32 and float64.  Timed in interleaved rounds, medians reported:

- `invlight.shade`, the public (N, 3) -> (N, 3) API over the structure-of-arrays kernel;
- `invlight.shade_soa`, the kernel itself ((x, y, z) in, (r, g, b) out, (N,) each);
- the memory bound: one XLA add over the same bytes (6N floats read, 3N written).

Then a fit's forward evaluation and its Gauss-Newton products by plain jax.jacfwd and by
the fitter's `Residuals.gauss_newton`, in forward evaluations (spot_sphere, 8 views at
128x128, both modes), and the older table: the general path over sizes and light
counts (infinite viewer), and the specialised path of a simple scene (records closed over as
constants).  Compile time (trace + lower + compile) is reported separately from the median
of repeated runs (at least 5; more while they fit in ~1.5 s).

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
from bench.runs import processor

import invlight
from invlight import shade_soa

jax.config.update("jax_enable_x64", True)  # both float32 and float64 rows

GENERAL = (
    "general path (records traced): positional spotlights with attenuation (1, 0.05, 0.01), "
    "spot exponent 8, cutoff 40-60 deg; material with emission, ambient, diffuse, specular, "
    "shininess 32; LightModel() (infinite viewer, clamp)"
)
SIMPLE = "specialised path (records concrete): one directional light, no specular"
BUDGET_S = 1.5  # target wall time of the timed repeats of one cell
MIN_REPEATS = 5
TARGET = 100.0  # M point-lights/s, float32, 1e6 points, 1 spotlight, local viewer, traced
ROUNDS = 15  # interleaved rounds of the headline comparison (--quick: 7)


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


def spot_scene():
    """The headline scene: one positional spotlight with attenuation, local viewer."""
    material, lights, _ = general_scene(1)
    return material, lights, invlight.LightModel(local_viewer=True)


def interleaved(cells, rounds):
    """{name: (median s, min s)} of compiled functions timed in interleaved rounds, so that
    a shared machine's load falls on every cell alike."""
    times = {name: [] for name in cells}
    for fn, args in cells.values():
        jax.block_until_ready(fn(*args))
    for _ in range(rounds):
        for name, (fn, args) in cells.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(t), min(t)) for name, t in times.items()}


def headline(n, rounds):
    """The issue's comparison at `n` points: rows of (dtype, path, median ms, M/s)."""
    rows = []
    for dtype in (jnp.float32, jnp.float64):
        P, N = points(n, dtype)
        Ps, Ns = tuple(P[:, i] for i in range(3)), tuple(N[:, i] for i in range(3))
        scene = cast(spot_scene(), dtype)
        x = jnp.ones(6 * n, dtype)

        def compiled(fn, *args):
            return jax.jit(fn).lower(*args).compile(), args

        cells = {
            "memory bound (XLA add, same bytes)": compiled(lambda x: x[: 3 * n] + x[3 * n :], x),
            "invlight.shade, (N, 3) API": compiled(
                lambda P, N, *r: invlight.shade(P, N, *r), P, N, *scene
            ),
            "shade_soa, SoA kernel": compiled(lambda P, N, *r: shade_soa(P, N, *r), Ps, Ns, *scene),
        }
        for path, (median_s, min_s) in interleaved(cells, rounds).items():
            rows.append(
                dict(
                    dtype=np.dtype(dtype).name,
                    points=n,
                    lights=1,
                    path=path,
                    median_ms=1e3 * median_s,
                    min_ms=1e3 * min_s,
                    mpl_per_s=n / median_s / 1e6,
                )
            )
    return rows


def fit_rows(rounds):
    """A fit's residuals (one forward evaluation) and its Gauss-Newton products (J^T J,
    J^T r): by plain jax.jacfwd of the residuals, and by the fitter's own
    `Residuals.gauss_newton` (vertex space, colours per channel), on spot_sphere, 8 views
    at 128x128, the scene's 14 free scalars (cutoff held), both modes, float32 and
    float64."""
    import data_synth
    import fitters

    synthetic = data_synth.make("spot_sphere", views=8, size=(128, 128), shading="vertex")
    scene = synthetic.scene
    scene = scene.replace(free=tuple(g for g in scene.free if not g.endswith("spot_cutoff")))
    gbufs = invlight.gbuffers(scene)
    params = fitters.free_parameters(scene)
    res = fitters.Residuals(scene, tuple(params))
    rows = []
    for mode in ("vertex", "fragment"):
        for dtype in (jnp.float32, jnp.float64):
            problem = fitters.make_problem(scene, synthetic.images, gbufs, mode=mode, dtype=dtype)
            x = jnp.asarray([p.get(scene) for p in params], dtype)
            edge = jnp.asarray(0.0, dtype)

            def jacfwd(x, problem):
                J = jax.jacfwd(lambda y: res(y, problem, edge))(x)
                return J.T @ J, J.T @ res(x, problem, edge)

            cells = {
                "residuals": (jax.jit(lambda x, p: res(x, p, edge)), (x, problem)),
                "J^T J, J^T r by jax.jacfwd": (jax.jit(jacfwd), (x, problem)),
                "J^T J, J^T r by Residuals.gauss_newton": (
                    jax.jit(lambda x, p: res.gauss_newton(x, p, edge)),
                    (x, problem),
                ),
            }
            m_res = int(res(x, problem, edge).shape[0])
            medians = interleaved(cells, rounds)
            forward = medians["residuals"][0]
            for what, (median_s, min_s) in medians.items():
                rows.append(
                    dict(
                        mode=mode,
                        dtype=np.dtype(dtype).name,
                        what=what,
                        residuals=m_res,
                        median_ms=1e3 * median_s,
                        min_ms=1e3 * min_s,
                        forward_evaluations=median_s / forward,
                    )
                )
    return rows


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
        processor=processor(),
        cpu_count=os.cpu_count(),
        devices=[str(d) for d in jax.devices()],
        jax=jax.__version__,
        platform=platform.platform(),
        load_average=os.getloadavg(),
    )
    print(
        f"machine: {machine['processor']}, os.cpu_count()={machine['cpu_count']}, "
        f"jax.devices()={machine['devices']}, "
        f"jax {machine['jax']}, {machine['platform']}, "
        f"load average {' '.join(f'{x:.2f}' for x in machine['load_average'])}"
    )
    rounds = 7 if args.quick else ROUNDS
    print(
        "\nheadline: 10^6 points, one positional spotlight (attenuation, exponent 8, cutoff 40), "
        f"local viewer, records traced; medians of {rounds} interleaved rounds"
    )
    print("| dtype | path | median ms | min ms | M point-lights/s |")
    print("|---|---|---|---|---|")
    head_rows = headline(10**6, rounds)
    for r in head_rows:
        print(
            f"| {r['dtype']} | {r['path']} | {r['median_ms']:.2f} | {r['min_ms']:.2f} "
            f"| {r['mpl_per_s']:.1f} |",
            flush=True,
        )
    for name in ("shade_soa, SoA kernel", "invlight.shade, (N, 3) API"):
        (got,) = [r for r in head_rows if r["dtype"] == "float32" and r["path"] == name]
        verdict = "met" if got["mpl_per_s"] >= TARGET else "missed"
        print(
            f"target {TARGET:g} M point-lights/s, float32, {name}: {verdict} "
            f"({got['mpl_per_s']:.1f})"
        )

    print("\na fit's evaluations, spot_sphere 8 views 128x128 (14 free scalars, cutoff held)")
    print("| mode | dtype | evaluation | residuals | median ms | min ms | forward evaluations |")
    print("|---|---|---|---|---|---|---|")
    try:
        fit = fit_rows(rounds)
    except ImportError as e:  # fitters or data_synth unavailable
        print(f"(skipped: {e})")
        fit = []
    for r in fit:
        print(
            f"| {r['mode']} | {r['dtype']} | {r['what']} | {r['residuals']:,} "
            f"| {r['median_ms']:.1f} | {r['min_ms']:.1f} | {r['forward_evaluations']:.1f} |",
            flush=True,
        )

    print(f"\nrows: {GENERAL}")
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

    if args.json:
        with open(args.json, "w") as f:
            record = dict(
                machine=machine,
                general=GENERAL,
                specialised=SIMPLE,
                headline=head_rows,
                fit=fit,
                rows=rows,
            )
            json.dump(record, f, indent=2)


if __name__ == "__main__":
    main()
