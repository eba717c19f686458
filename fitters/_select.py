"""Model selection: which terms of the lighting equation do the images support?

Each candidate term present in the free set is removed in turn (set to its "absent"
value and held), the reduced model is refitted, and the two fits are compared by the
Bayesian information criterion (`information_criteria`: BIC = m ln(RSS/m) + k ln m, RSS
floored at float precision).  A term is supported when removing it raises the BIC by
more than 10 ("very strong" evidence on Kass and Raftery's scale).
"""

from __future__ import annotations

import numpy as np

from invlight.pytree import replace

from ._fit import fit

__all__ = ["TERMS", "select_terms"]

# term -> (how to remove it from a scene, the free groups it removes)
TERMS = {
    "specular": ("material.specular", ("material.specular", "material.shininess")),
    "spot_exponent": ("lights.{i}.spot_exponent", ("lights.{i}.spot_exponent",)),
    "k1": ("lights.{i}.attenuation[1]", ()),
    "k2": ("lights.{i}.attenuation[2]", ()),
}
BIC_THRESHOLD = 10.0


def _without(scene, term: str, i: int):
    """`scene` with `term` (of light i) set to its absent value."""
    if term == "specular":
        return scene.replace(material=replace(scene.material, specular=np.zeros(3)))
    light = scene.lights[i]
    if term == "spot_exponent":
        light = replace(light, spot_exponent=np.float64(0.0))
    else:
        k = np.array(light.attenuation, np.float64)
        k[1 if term == "k1" else 2] = 0.0
        light = replace(light, attenuation=k)
    lights = list(scene.lights)
    lights[i] = light
    return scene.replace(lights=tuple(lights))


def select_terms(scene, images, *, full=None, **options) -> list[dict]:
    """Compare the scene's free model with each nested model that drops one term.

    Returns one row per candidate: term, light (or None), delta_bic (reduced - full) and
    supported.  `full` is an existing FitResult of the full model; `options` go to `fit`.
    """
    full = fit(scene, images, **options) if full is None else full
    free = list(full.stats.free)
    bic_full = full.stats.bic
    rows = []
    candidates = [("specular", None)] if "material.specular" in free else []
    for i in range(len(scene.lights)):
        if f"lights.{i}.spot_exponent" in free:
            candidates.append(("spot_exponent", i))
        if f"lights.{i}.attenuation" in free:
            candidates += [("k1", i), ("k2", i)]
    for term, i in candidates:
        # Start the reduced fit from the full fit, with the term removed.
        reduced_scene = _without(full.scene, term, i or 0)
        drop = {g.format(i=i) for g in TERMS[term][1]}
        reduced_free = [g for g in free if g not in drop]
        hold = [TERMS[term][0].format(i=i)] if term in ("k1", "k2") else []
        reduced = fit(reduced_scene, images, free=reduced_free, hold=hold, **options)
        delta = reduced.stats.bic - bic_full
        rows.append(
            {"term": term, "light": i, "delta_bic": delta, "supported": delta > BIC_THRESHOLD}
        )
    return rows
