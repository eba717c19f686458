"""What the data determine: gauges (exactly degenerate directions), standard errors and
correlations, all from the Jacobian of the residuals, in float64.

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


def _null_space(J, active, norms, tol):
    Jn = J[:, active] / norms[active]
    _, s, vt = np.linalg.svd(Jn, full_matrices=False)
    return vt[s <= tol * s[0]]


def find_gauges(J: np.ndarray, names: list[str], tol: float = GAUGE_TOL) -> list[Degeneracy]:
    """The degenerate directions of J (m, n): parameters with no effect, then the null
    space of the rest, with the parameters to hold (by `_hold_priority`) to remove it."""
    norms = np.linalg.norm(J, axis=0)
    scale = norms.max() if norms.size and norms.max() > 0 else 1.0
    dead = tuple(i for i in range(J.shape[1]) if norms[i] <= tol * scale)
    found = [Degeneracy(dead, dead)] if dead else []
    active = [i for i in range(J.shape[1]) if i not in dead]
    if len(active) < 2:
        return found
    null = _null_space(J, active, norms, tol)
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
        null = _null_space(J, active, norms, tol)
    found.append(Degeneracy(members, tuple(held)))
    return found


def covariance(J: np.ndarray, r: np.ndarray, n_free: int) -> tuple[np.ndarray, float]:
    """sigma^2 (J^T J)^-1 with sigma^2 = |r|^2 / (m - n), and sigma^2.

    Computed through the SVD of the column-normalised J, so that badly scaled columns
    cost no precision; directions with singular value below GAUGE_TOL are left out (a
    pseudo-inverse), and the parameters in them are the ones `find_gauges` reports."""
    m = J.shape[0]
    sigma2 = float(r @ r) / max(m - n_free, 1)
    norms = np.linalg.norm(J, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
    keep = s > GAUGE_TOL * s[0]
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    cov = (vt.T * inv) @ vt / np.outer(norms, norms)
    return sigma2 * cov, sigma2
