"""What the data determine: gauges (exactly degenerate directions), standard errors and
correlations, all from the Gram matrix G = JᵀJ of the residuals' Jacobian, in float64.

G is n x n however many pixels there are (an SVD of J itself, m x n, cost more than the
whole solve).  The singular values of the column-normalised J are the square roots of
the eigenvalues of the normalised G; rounding in G (about 1e-16 of its largest entry)
puts an exact null direction's singular value near 1e-8, below GAUGE_TOL.

A direction v of the column-normalised Jacobian with singular value below `tol` (relative
to the largest) is a combination of parameters the images cannot separate: light colour x
material colour, the common scale of (k0, k1, k2) against the colours, or a parameter with
no effect on any pixel (a specular exponent where no highlight is seen).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._problem import flat_residuals
from ._programs import program

__all__ = [
    "Analysis",
    "Degeneracy",
    "analyse",
    "covariance",
    "find_gauges",
    "information_criteria",
    "gram_blocks",
    "value_gram",
]

GAUGE_TOL = 1e-7
# Residuals below this rms are float precision, not signal: the information criteria floor
# RSS at m RSS_FLOOR^2, so that noise-free fits of equally good models tie.
RSS_FLOOR = 1e-7


@dataclasses.dataclass(frozen=True)
class Degeneracy:
    members: tuple[int, ...]  # the parameters that only combinations of are determined
    held: tuple[int, ...]  # those held fixed to remove the degenerate directions


def _hold_priority(name: str) -> int:
    # Hold the light's colour first (the conventional gauge: light intensity), then the
    # constant attenuation k0, the global ambient, the material's ambient, and only then
    # other material values.
    field = name.split(".")[-1].split("[")[0]
    if name.startswith("lights.") and field in ("diffuse", "specular", "ambient"):
        return 0
    if "attenuation[0]" in name:
        return 1
    if name.startswith("light_model."):
        return 2
    if name.startswith("material.ambient"):
        return 3
    return 4


def column_norms(G: np.ndarray) -> np.ndarray:
    """The norms of J's columns, from G = JᵀJ."""
    return np.sqrt(np.maximum(np.diag(G), 0.0))


def _singular(G, active, norms):
    """Singular values (descending) and right singular vectors (rows) of J[:, active]
    with unit columns, from G."""
    a = np.asarray(active)
    w, V = np.linalg.eigh(G[np.ix_(a, a)] / np.outer(norms[a], norms[a]))
    return np.sqrt(np.maximum(w[::-1], 0.0)), V[:, ::-1].T


def _null_space(G, active, norms, tol):
    s, vt = _singular(G, active, norms)
    return vt[s <= tol * s[0]]


def find_gauges(G: np.ndarray, names: list[str], tol: float = GAUGE_TOL) -> list[Degeneracy]:
    """The degenerate directions of J, given G = JᵀJ (n, n): parameters with no effect,
    then the null space of the rest, with the parameters to hold (by `_hold_priority`)
    to remove it."""
    norms = column_norms(G)
    scale = norms.max() if norms.size and norms.max() > 0 else 1.0
    dead = tuple(i for i in range(G.shape[1]) if norms[i] <= tol * scale)
    found = [Degeneracy(dead, dead)] if dead else []
    active = [i for i in range(G.shape[1]) if i not in dead]
    if len(active) < 2:
        return found
    null = _null_space(G, active, norms, tol)
    if len(null) == 0:
        return found
    weight = np.linalg.norm(null, axis=0)
    members = tuple(active[k] for k in np.flatnonzero(weight > 1e-3))
    held = []
    while len(null) and len(active) > 1:
        weight = np.linalg.norm(null, axis=0)
        candidates = [active[k] for k in np.flatnonzero(weight > 1e-3)]
        pick = min(candidates, key=lambda i: (_hold_priority(names[i]), -weight[active.index(i)]))
        held.append(pick)
        active.remove(pick)
        null = _null_space(G, active, norms, tol)
    found.append(Degeneracy(members, tuple(held)))
    return found


def covariance(G: np.ndarray, rss: float, m: int) -> tuple[np.ndarray, float]:
    """sigma^2 (JᵀJ)^-1 with sigma^2 = rss / (m - n), and sigma^2, for G = JᵀJ (n, n)
    over m residuals whose squares sum to rss.

    Computed on the column-normalised problem, so that badly scaled columns cost no
    precision; directions with singular value below GAUGE_TOL are left out (a
    pseudo-inverse), and the parameters in them are the ones `find_gauges` reports."""
    n = G.shape[0]
    sigma2 = float(rss) / max(m - n, 1)
    norms = column_norms(G)
    norms = np.where(norms > 0, norms, 1.0)
    s, vt = _singular(G, range(n), norms)
    keep = s > GAUGE_TOL * s[0]
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    cov = (vt.T * inv) @ vt / np.outer(norms, norms)
    return sigma2 * cov, sigma2


def information_criteria(rss: float, m: int, n: int) -> tuple[float, float]:
    """(AIC, BIC) = (m ln(RSS/m) + 2n, m ln(RSS/m) + n ln m) of a least-squares fit of n
    parameters to m residuals, RSS floored at m RSS_FLOOR^2.  The one definition: FIT.json's
    and model selection's."""
    m = max(int(m), 1)
    fit = m * math.log(max(float(rss), m * RSS_FLOOR**2) / m)
    return fit + 2 * n, fit + n * math.log(m)


def value_gram(residuals, values, problem, smoothing):
    """(JᵀJ, Jᵀr, r's three channels) of `residuals` (a Residuals) at `values`, with the
    spot's edge smoothed by `smoothing` (degrees; 0 is GL's exact edge):
    `Residuals.gauss_newton`, its blocks compiled (`gram_blocks`) and summed on the host
    (JᵀJ and Jᵀr as NumPy arrays in the working precision, r as the program gives it)."""
    if not residuals.spotlit:
        # The edge changes nothing: one input for every width, so that a kept result
        # serves them all (a fit's start asks at 4 degrees, then at 0, at the same point).
        smoothing = np.zeros_like(smoothing)
    Gs, gs, r = gram_blocks(residuals, values, problem, smoothing)
    n = len(residuals.params)
    dtype = np.asarray(values).dtype
    G, g = np.zeros((n, n), dtype), np.zeros(n, dtype)
    for idx, Gc, gc in zip(residuals.block_index(problem), Gs, gs):
        G[np.ix_(idx, idx)] += np.asarray(Gc)
        g[idx] += np.asarray(gc)
    return G, g, r


@program(remember=4)
def gram_blocks(residuals, values, problem, smoothing):
    """`Residuals.gauss_newton_blocks`: the one compiled function of a fit's products."""
    return residuals.gauss_newton_blocks(values, problem, smoothing)


def gauge_warning(g: Degeneracy, names, starts, held_now: bool = True) -> str:
    """The warning for gauge g; `starts` are the parameters' scene values."""
    members = ", ".join(names[i] for i in g.members)
    if len(g.members) == len(g.held):
        what = f"{members}: no effect on the images"
    else:
        k = len(g.members) - len(g.held)
        what = f"{members}: the images determine only {k} combination{'s' * (k > 1)} of these"
    if not held_now:
        return f"{what} (at the solution); their values are not measured"
    held = ", ".join(f"{names[i]} = {starts[i]:g}" for i in g.held)
    return f"{what}; held at their scene values: {held}"


@dataclasses.dataclass(frozen=True)
class Analysis:
    """What the images say about the fitted values (float64, every covered pixel)."""

    stderr: np.ndarray  # per free scalar; NaN where not measured
    correlation: np.ndarray  # (n, n) over every free scalar; NaN rows for held ones
    undetermined: frozenset[int]  # members of a gauge found at the solution
    warnings: tuple[str, ...]
    residuals: np.ndarray  # (m,): on GL's exact edge, linear loss
    reduced_chi2: float  # rss / (m - n)

    @property
    def rss(self) -> float:
        return float(self.residuals @ self.residuals)

    @property
    def m(self) -> int:
        return self.residuals.size


def analyse(residuals, values, problem, active, smoothing, resolution, names) -> Analysis:
    """Standard errors, correlations and gauges at `values` (every free scalar's value)
    of the `active` scalars.

    The analysis is in the parameters' own units (not the transformed ones, whose
    derivative vanishes on a bound).  The Jacobian is taken at the narrowest smoothed
    spot edge `smoothing`: at GL's exact edge the cutoff's column is zero, though the
    images do determine it (to about `resolution`, the plateau of its search, degrees).
    """
    params = residuals.params
    v = np.asarray(values, np.float64)
    G, _, r = value_gram(residuals, v, problem, np.asarray(smoothing, np.float64))
    G = np.asarray(G)
    cut = [k for k, p in enumerate(params) if p.field == "spot_cutoff"]
    if cut:
        # Everything but the cutoffs on GL's exact edge: the smoothed edge's tails light
        # pixels that no light reaches, and would make a colour seen nowhere look measured.
        G_exact, _, r = value_gram(residuals, v, problem, np.asarray(0.0))
        G_exact = np.array(G_exact)
        G_exact[cut, :], G_exact[:, cut] = G[cut, :], G[:, cut]
        G = G_exact
    r = flat_residuals(r)
    active = list(active)
    G, rss, m = G[np.ix_(active, active)], float(r @ r), r.size
    # Parameters that become undetermined only at the solution (e.g. a highlight fitted away).
    undetermined, warnings = set(), []
    for g in find_gauges(G, [names[i] for i in active]):
        g = Degeneracy(tuple(active[i] for i in g.members), tuple(active[i] for i in g.held))
        undetermined |= set(g.members)
        warnings.append(gauge_warning(g, names, None, held_now=False))
    cov, sigma2 = covariance(G, rss, m)
    n = len(params)
    stderr = np.full(n, np.nan)
    stderr[active] = np.sqrt(np.maximum(np.diag(cov), 0))
    # A cutoff is known no better than the plateau of its search (uniform: width / sqrt 12).
    stderr = np.maximum(stderr, resolution / math.sqrt(12))
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    correlation = np.full((n, n), np.nan)
    correlation[np.ix_(active, active)] = cov / np.outer(
        np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1)
    )
    return Analysis(stderr, correlation, frozenset(undetermined), tuple(warnings), r, sigma2)
