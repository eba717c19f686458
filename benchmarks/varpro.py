"""Does variable projection cut a fit's steps?  A measurement (issue #11's question).

The image is linear in the colours given the other ("nonlinear") parameters θ.  Variable
projection solves the colours exactly inside each evaluation and steps in θ alone, with
Kaufman's Jacobian, whose Gram matrix is the Schur complement of the full one:
G_θθ - G_θc G_cc⁻¹ G_cθ (and gradient g_θ - G_θc G_cc⁻¹ g_c).  Both are formed from the
fit's own Gauss-Newton products (`Residuals.gauss_newton`), so the two methods below share
everything but the method: the same Levenberg-Marquardt damping rule, start, stopping rule
and product function.  Each trial point of variable projection costs two evaluations
(one to solve the colours there, one at the solved colours); the plain method's one.

    python benchmarks/varpro.py [--views 8 --size 128 --mode fragment --noise none]

Prints, per method: steps, product evaluations, and the parameter error after each.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench.cases import Cases  # noqa: E402

import fitters  # noqa: E402

RTOL = 1e-10  # stop when an accepted step lowers the cost by less than this, relatively


class Counted:
    """The products at a point, counted."""

    def __init__(self, residuals, problem):
        self.products, self.problem, self.calls = jax.jit(residuals.gauss_newton), problem, 0

    def __call__(self, v):
        self.calls += 1
        G, g, r = self.products(jnp.asarray(v), self.problem, jnp.asarray(0.0))
        r = fitters.flat_residuals(r)
        return np.asarray(G), np.asarray(g), 0.5 * float(r @ r)


def _damped(H, g, lam):
    D = np.diag(np.maximum(np.diag(H), 1e-300))
    return np.linalg.solve(H + lam * D, -g)


def _levenberg(start, propose, products, error, max_steps=100):
    """The damping loop both methods share: from `start` = (v, (G, g, cost)), try
    `propose(v, G, g, lam)` = (trial, its (G, g, cost)); accept a lower cost and relax the
    damping, else raise it; stop when an accepted step gains less than RTOL."""
    v, (G, g, cost) = start
    lam, history = 1e-2, []
    for step in range(max_steps):
        trial, (Gt, gt, ct) = propose(v, G, g, lam)
        if ct < cost:
            done = cost - ct <= RTOL * cost
            v, G, g, cost, lam = trial, Gt, gt, ct, lam / 3
            history.append((step + 1, products.calls, error(v)))
            if done:
                break
        else:
            lam *= 2
    return v, history


def lm(products, v, _, error):
    """Plain Levenberg-Marquardt on every free scalar."""

    def propose(v, G, g, lam):
        trial = v + _damped(G, g, lam)
        return trial, products(trial)

    return _levenberg((v, products(v)), propose, products, error)


def varpro(products, v, colours, error):
    """Variable projection: colours solved at every point, steps in θ (Kaufman)."""
    c = np.asarray(colours)
    nl = np.setdiff1d(np.arange(len(v)), c)

    def solved(v):
        """(v with its colours solved, the products there)."""
        G, g, _ = products(v)
        v = v.copy()
        v[c] += -np.linalg.pinv(G[np.ix_(c, c)], hermitian=True) @ g[c]
        return v, products(v)

    def propose(v, G, g, lam):
        inv = np.linalg.pinv(G[np.ix_(c, c)], hermitian=True)
        H = G[np.ix_(nl, nl)] - G[np.ix_(nl, c)] @ inv @ G[np.ix_(c, nl)]
        trial = v.copy()
        trial[nl] += _damped(H, g[nl] - G[np.ix_(nl, c)] @ inv @ g[c], lam)
        return solved(trial)

    return _levenberg(solved(v), propose, products, error)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--mode", default="fragment")
    ap.add_argument("--noise", default="none")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    case = Cases().get(a.views, a.size, free="no-cutoff", mode=a.mode, noise=a.noise)
    problem = fitters.make_problem(case.scene, case.images, case.gbufs, mode=a.mode)
    residuals = fitters.Residuals(case.scene, tuple(case.params))
    colours = [k for k, p in enumerate(case.params) if p.field in fitters.COLOUR_FIELDS]
    v0 = np.array([p.get(case.scene) for p in case.params])
    error = lambda v: case.param_error(v)[0]  # noqa: E731
    print(
        f"{case.label} {a.mode}, noise {a.noise}: {len(v0)} free, {len(colours)} colours, "
        f"{case.pixels} pixels; start error {error(v0):.3g}"
    )
    for name, method in (("LM", lm), ("variable projection", varpro)):
        products = Counted(residuals, problem)
        _, history = method(products, v0, colours, error)
        first = next((h for h in history if h[2] <= 1e-4), None)
        last = history[-1]
        print(
            f"{name:20s} converged: {last[0]:3d} steps, {last[1]:3d} evaluations, error "
            f"{last[2]:.2g}; error <= 1e-4 after "
            + (f"{first[0]} steps, {first[1]} evaluations" if first else "never")
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
