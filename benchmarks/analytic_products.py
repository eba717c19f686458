"""How fast could a fragment-mode evaluation of the products be?  A measurement (issue #11).

The fit's products (`Residuals.gauss_newton_blocks`) take the nonlinear tangents by
linearising the shading and applying the linear map to one unit tangent at a time, in a
loop (`fitters._problem`'s `_rest_tangents`, `_row_tangents`).  For the bench's scene
(one positional spotlight, local viewer, unclamped, linear loss, the cutoff held) this
script writes the same products by hand: from the light's geometry at the pixels that
the problem holds (`invlight.with_light_geometry`), then per channel the residual and the eight
columns that reach it (three colours, shininess, k0, k1, k2, the spot exponent) in
closed form, and one Gram of them.  It checks the two agree and times them alternately.

    python benchmarks/analytic_products.py [--views 8 --size 128]

Prints the largest relative differences of JᵀJ, Jᵀr and r, and per round the median
time of each (and of their lowering and compile, once).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench.cases import Cases  # noqa: E402


def geometry(scene, chunk):
    """The spotlight's geometry at the chunk's points, float64, from the one the fit's
    problem holds (`invlight.with_light_geometry`): d, the cone's indicator,
    log(-VP . s), max(n . VP, 0), (n . VP > 0) & (n . h > 0), log(n . h)."""
    g = {k: np.asarray(x) for k, x in chunk.geometry[0].arrays.items()}
    d, cos_spot, n_dot_vp, n_dot_h = g["d"], g["cos_spot"], g["n_dot_vp"], g["n_dot_h"]
    inside = (cos_spot >= np.cos(np.deg2rad(float(scene.lights[0].spot_cutoff)))) & (cos_spot > 0)
    lit = (n_dot_vp > 0) & (n_dot_h > 0)
    return [
        jnp.asarray(x)
        for x in (
            d,
            inside.astype(float),
            np.log(np.where(cos_spot > 0, cos_spot, 1)),
            np.maximum(n_dot_vp, 0),
            lit.astype(float),
            np.log(np.where(n_dot_h > 0, n_dot_h, 1)),
        )
    ]


def analytic(scene):
    """The products (per channel: G (8, 8), g (8,), r) of the free values v (ambient,
    diffuse, specular (3 each), shininess, k0, k1, k2, exponent) at the geometry."""
    light, model = scene.lights[0], scene.light_model
    ga, La, Ld, Ls = (
        jnp.asarray(x) for x in (model.ambient, light.ambient, light.diffuse, light.specular)
    )

    @jax.jit
    def products(v, geo, observed):
        d, inside, log_cos, diffuse, lit, log_nh = geo
        ma, md, ms = v[0:3], v[3:6], v[6:9]
        s, k0, k1, k2, e = v[9], v[10], v[11], v[12], v[13]
        att = 1 / (k0 + k1 * d + k2 * d * d)
        scale = att * inside * jnp.exp(e * log_cos)
        f_d = scale * diffuse
        f_s = scale * lit * jnp.exp(s * log_nh)
        Gs, gs, rs = [], [], []
        for c in range(3):
            lighting = ma[c] * La[c] * scale + md[c] * Ld[c] * f_d + ms[c] * Ls[c] * f_s
            r = ma[c] * ga[c] + lighting - observed[:, c]
            J = jnp.stack(
                [
                    ga[c] + La[c] * scale,
                    Ld[c] * f_d,
                    Ls[c] * f_s,
                    ms[c] * Ls[c] * f_s * log_nh,
                    -att * lighting,
                    -att * d * lighting,
                    -att * d * d * lighting,
                    lighting * log_cos,
                ]
            )
            Gs.append(J @ J.T)
            gs.append(J @ r)
            rs.append(r)
        return Gs, gs, rs

    return products


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import fitters

    case = Cases().get(args.views, args.size, free="no-cutoff")
    scene = case.scene
    params = fitters.free_parameters(scene, list(case.free), ())
    expected = ["material.ambient", "material.diffuse", "material.specular"]
    names = [p.name for p in params]
    assert [n[:-3] for n in names[:9]] == [g for g in expected for _ in range(3)], names
    assert names[9:] == [
        "material.shininess",
        *(f"lights.0.attenuation[{i}]" for i in range(3)),
        "lights.0.spot_exponent",
    ], names
    residuals = fitters.Residuals(scene, tuple(params))
    problem = fitters.make_problem(scene, case.images, case.gbufs)
    (chunk,) = problem.frames.chunks
    geo = geometry(scene, chunk)
    products = analytic(scene)
    values = np.array([p.get(scene) for p in params]) * 1.02

    t0 = time.perf_counter()
    products.lower(jnp.asarray(values), geo, problem.observed).compile()
    compile_s = time.perf_counter() - t0
    Gs, gs, rs = jax.block_until_ready(products(jnp.asarray(values), geo, problem.observed))
    fits = jax.jit(residuals.gauss_newton)  # (GL's exact edge: no spot smoothing)
    G, g, r = (np.asarray(x) for x in fits(jnp.asarray(values), problem))
    Ga, ga = np.zeros((14, 14)), np.zeros(14)
    for c in range(3):
        index = [c, 3 + c, 6 + c, 9, 10, 11, 12, 13]
        Ga[np.ix_(index, index)] += np.asarray(Gs[c])
        ga[index] += np.asarray(gs[c])
    rel = lambda a, b: float(np.abs(a - b).max() / np.abs(b).max())  # noqa: E731
    print(
        f"{case.pixels} pixels: JtJ {rel(Ga, G):.1e}, Jtr {rel(ga, g):.1e}, "
        f"r {max(rel(np.asarray(a), np.asarray(b)) for a, b in zip(rs, r)):.1e} apart; "
        f"the hand-written products lowered and compiled in {compile_s:.2f} s"
    )

    def median_ms(fn, n=31):
        times = []
        for i in range(n):
            v = values * (1 + 1e-9 * i)
            t = time.perf_counter()
            jax.block_until_ready(fn(v))
            times.append(time.perf_counter() - t)
        return 1e3 * float(np.median(times))

    for k in range(args.rounds):
        mine = median_ms(lambda v: products(jnp.asarray(v), geo, problem.observed))
        theirs = median_ms(lambda v: fits(jnp.asarray(v), problem))
        ratio = theirs / mine
        print(f"round {k}: hand-written {mine:.2f} ms, the fit's {theirs:.2f} ms: {ratio:.2f}x")


if __name__ == "__main__":
    main()
