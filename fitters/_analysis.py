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

import numpy as np

GAUGE_TOL = 1e-7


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
