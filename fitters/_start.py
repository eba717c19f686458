"""The start of a solve: which scalars the images determine, where the colours start, and
the scale of each scalar the solver sees.

All from one Jacobian at the scene's values, in float64, on the first pixel level: its
Gram matrix G = JᵀJ gives the gauges (combinations the images cannot separate, held at
their scene values), the colours' best values for the other starting values (the
colours enter the shading linearly, so one linear solve finds them), and the column
norms that scale the solver's unknowns to unit size.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._analysis import column_norms, find_gauges, gauge_warning, value_gram
from ._params import COLOUR_FIELDS
from ._problem import sum_of_squares
from ._solve import SPOT_SCHEDULE, values_of

__all__ = ["Start", "start"]


@dataclasses.dataclass(frozen=True)
class Start:
    u: np.ndarray  # every free scalar's unconstrained starting value
    d: np.ndarray  # per active scalar: u = u0 + d z, z the solver's unknowns
    active: tuple[int, ...]  # the scalars the solver moves (the others are held)
    held: frozenset[int]
    undetermined: frozenset[int]  # members of a gauge: not measured by the images
    warnings: tuple[str, ...]


def start(scene, params, residuals, problem) -> Start:
    """The start of a fit of `params` (`residuals` = Residuals(scene, params)) on
    `problem` (float64: the first pixel level)."""
    scene_values = np.array([p.get(scene) for p in params])
    u = np.array([p.to_unconstrained(x) for p, x in zip(params, scene_values)])
    v = values_of(params, u)
    G, g, r = value_gram(residuals, v, problem, np.asarray(SPOT_SCHEDULE[0]))
    G, g = np.asarray(G), np.asarray(g)
    names = [p.name for p in params]
    gauges = find_gauges(_in_u(G, params, u), names)
    held = {i for gauge in gauges for i in gauge.held}
    active = tuple(i for i in range(len(params)) if i not in held)
    colours = [i for i in active if params[i].field in COLOUR_FIELDS]
    if colours:
        # The values the solve sees at u (`Space.values_at`: the held ones at the scene's),
        # so that its first step finds the products of the better one already computed.
        def at(u):
            out = values_of(params, u)
            out[list(held)] = scene_values[list(held)]
            return out

        # Kept only where it lowers the cost: clamping and censoring make the model only
        # piecewise linear in the colours.  Its cost is taken on GL's exact edge (products
        # the solve's first step then finds computed) and compared with the start's own,
        # on the edge of the start's Jacobian (the start on the exact edge would be an
        # evaluation for this comparison alone).
        u_try = np.array(u)
        v_try = best_colours(G, g, v, colours, params)
        u_try[colours] = [params[i].to_unconstrained(v_try[i]) for i in colours]
        tried = value_gram(residuals, at(u_try), problem, np.asarray(0.0))[2]
        if sum_of_squares(tried) < sum_of_squares(r):
            u = u_try
    # (The colours' columns do not depend on the colours; the others' scales are still
    # close enough to condition the solve.)
    norms = column_norms(_in_u(G, params, u))[list(active)]
    d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
    return Start(
        u,
        d,
        active,
        frozenset(held),
        frozenset(i for gauge in gauges for i in gauge.members),
        tuple(gauge_warning(gauge, names, [p.get(scene) for p in params]) for gauge in gauges),
    )


def _in_u(G, params, u) -> np.ndarray:
    """G = JᵀJ in the parameters' values, as it is in their unconstrained u."""
    dv_du = np.array([p.dvalue_du(u[k]) for k, p in enumerate(params)])
    return G * np.outer(dv_du, dv_du)


def best_colours(G, g, v, colours, params) -> np.ndarray:
    """v with the entries `colours` moved towards the minimum of the linear model (G = JᵀJ,
    g = Jᵀr at v, in values)."""
    c = np.asarray(colours)
    scale = np.sqrt(np.maximum(np.diag(G)[c], 1e-300))
    A = G[np.ix_(c, c)] / np.outer(scale, scale)
    step = -(np.linalg.pinv(A, rcond=1e-10, hermitian=True) @ (g[c] / scale)) / scale
    # Never onto a bound, where the transforms are flat and a solver could not leave:
    # at most three quarters of the way from the start to either end.
    out = np.array(v, np.float64)
    for i, s in zip(c, step):
        lo, hi = params[i].lo, params[i].hi
        out[i] = min(max(v[i] + s, v[i] - 0.75 * (v[i] - lo)), v[i] + 0.75 * (hi - v[i]))
    return out
