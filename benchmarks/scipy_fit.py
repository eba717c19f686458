"""Fit a scene's free parameters with scipy instead of `invlight fit`: the obvious script a
user of this library would write, and `invlight bench`'s whole-process peer.

    python benchmarks/scipy_fit.py SET/scene.json [--out scipy_fit.json]

The model is fitters' own residual (`fitters.Residuals` on `fitters.make_problem`) as a
function of the free parameters' values; scipy.optimize.least_squares(method="trf")
solves it inside GL's ranges (as bounds), from scene.json's values, with the Jacobian by
jax.jacfwd.  Writes {"parameters": [{"name", "value"}], "nfev", "njev", "status",
"cost", "rmse", "solve_seconds", "seconds"}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

t_start = time.perf_counter()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import fitters  # noqa: E402
import invlight  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene", type=Path, help="scene.json (or the folder that holds it)")
    ap.add_argument("--out", type=Path, default=Path("scipy_fit.json"))
    a = ap.parse_args(argv)
    path = a.scene / "scene.json" if a.scene.is_dir() else a.scene

    jax.config.update("jax_enable_x64", True)
    scene = invlight.load_scene(path)
    images = invlight.load_images(scene)
    problem = fitters.make_problem(scene, images, invlight.gbuffers(scene))
    params = fitters.free_parameters(scene)
    model = fitters.Residuals(scene, tuple(params))

    residuals = eqx.filter_jit(model)
    jacobian = eqx.filter_jit(jax.jacfwd(model))

    def fun(x):
        return np.asarray(residuals(x, problem))

    def jac(x):
        return np.asarray(jacobian(x, problem))

    x0 = np.array([p.get(scene) for p in params])
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    x0 = np.clip(x0, lo, hi)
    t0 = time.perf_counter()
    res = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac")
    solve_seconds = time.perf_counter() - t0

    out = dict(
        parameters=[dict(name=p.name, value=float(v)) for p, v in zip(params, res.x)],
        nfev=int(res.nfev),
        njev=int(res.njev),
        status=int(res.status),
        message=res.message,
        cost=float(res.cost),
        rmse=float(np.sqrt(np.mean(res.fun**2))),
        solve_seconds=solve_seconds,
        seconds=time.perf_counter() - t_start,
    )
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{res.message} after {res.nfev} evaluations in {solve_seconds:.2f} s; wrote {a.out}")
    return 0 if res.status > 0 else 3


if __name__ == "__main__":
    raise SystemExit(main())
