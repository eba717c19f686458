"""Fits: noise-free round trips, the spot cutoff, gauges, LDR censoring and calibrated
uncertainty, on data_synth's presets at small sizes."""

import math

import equinox as eqx
import numpy as np
import pytest

import data_synth
import fitters
from invlight import InvlightError, gbuffers


def truth(s, name):
    return fitters.Parameter.named(name).get(s.truth)


def rel_error(s, p):
    t = truth(s, p["name"])
    return abs(p["value"] - t) / max(abs(t), 1e-12)


@pytest.fixture(scope="module")
def spot():
    return data_synth.make("spot_sphere", size=(40, 40), views=3, seed=2)


@pytest.mark.parametrize("dtype, tol", [("float64", 1e-6), ("float32", 1e-3)])
def test_noise_free_round_trip_recovers_every_parameter(spot, dtype, tol):
    result = fitters.fit(spot.scene, list(spot.images), dtype=dtype)
    assert result.converged, result.stats
    assert result.warnings == []
    for p in result.parameters:
        assert p["identifiable"], p
        if p["name"].endswith("spot_cutoff"):
            # Known to the resolution of the images: the width of the search's plateau.
            assert abs(p["value"] - truth(spot, p["name"])) <= math.sqrt(12) * p["stderr"] + 1e-9
            assert p["stderr"] < 0.05
        else:
            assert rel_error(spot, p) <= tol, p
    assert result.stats.rmse < (1e-8 if dtype == "float64" else 1e-5)
    fit_json = result.to_json()
    assert fit_json["format"] == "invlight.fit/1"
    assert len(fit_json["parameters"]) == len(result.parameters)


def test_a_float32_fit_ends_at_the_float64_solution(spot, monkeypatch):
    # Its last step is a float64 Gauss-Newton step on every pixel (`fitters._solve.refine`):
    # float32's resolution of the cost can stop its solve short (under k2 = 50 on an
    # AVX-512 machine, k0 1.2e-3 off).  Here the solve's end is also moved 1e-4 off in
    # the solver's unknowns (the cutoff, which the step holds, left where it was), and the
    # step must bring it back.
    import dataclasses

    import fitters._fit

    def error(result):
        return max(rel_error(spot, p) for p in result.parameters if "cutoff" not in p["name"])

    wide = fitters.fit(spot.scene, list(spot.images), dtype="float64")
    plain = fitters.fit(spot.scene, list(spot.images), dtype="float32")
    solve = fitters._fit.solve

    def short(settings, space, *args):
        solution = solve(settings, space, *args)
        off = np.array([0.0 if p.field == "spot_cutoff" else 1e-4 for p in space.sub])
        return dataclasses.replace(solution, u=solution.u + off)

    monkeypatch.setattr(fitters._fit, "solve", short)
    narrow = fitters.fit(spot.scene, list(spot.images), dtype="float32")
    monkeypatch.setattr(fitters._fit, "refine", lambda settings, space, u, problem: u)
    unrefined = fitters.fit(spot.scene, list(spot.images), dtype="float32")

    assert error(unrefined) > 1e-4  # (4.7e-4; the step: 2.8e-7, its square's size)
    assert error(narrow) < error(unrefined) / 100 and error(plain) < 1e-6
    for result in (plain, narrow):
        for a, b in zip(result.parameters, wide.parameters):
            assert a["value"] == pytest.approx(b["value"], rel=1e-6, abs=1e-9), a["name"]
    assert narrow.stats.rmse < unrefined.stats.rmse


def test_coarse_to_fine_schedule_reaches_the_full_resolution_answer(spot):
    """subsample=(1/4, 1): annealed on a quarter of the pixels, finished on all of them;
    the answer is the full-resolution one (noise-free: the truth)."""
    result = fitters.fit(spot.scene, list(spot.images), subsample=(0.25, 1.0))
    assert result.converged, result.stats
    assert result.stats.subsample == [0.25, 1.0]
    covered = sum(len(gb.pixel) for gb in gbuffers(spot.scene))
    assert result.stats.n_residuals == 3 * covered  # the analysis: every covered pixel
    for p in result.parameters:
        if not p["name"].endswith("spot_cutoff"):
            assert rel_error(spot, p) <= 1e-6, p
    with pytest.raises(InvlightError, match="ascending"):
        fitters.fit(spot.scene, list(spot.images), subsample=(1.0, 0.5))


def test_cutoff_from_five_degrees_off_in_vertex_mode():
    s = data_synth.make("spot_sphere", size=(40, 40), views=3, seed=3, shading="vertex")
    true_cutoff = truth(s, "lights.0.spot_cutoff")
    light = eqx.tree_at(lambda li: li.spot_cutoff, s.truth.lights[0], np.float64(true_cutoff + 5))
    start = s.truth.replace(lights=(light,), material=s.scene.material,
                            free=("material.diffuse", "lights.0.spot_cutoff"))
    start = start.replace(material=eqx.tree_at(lambda m: m.diffuse, s.truth.material,
                                               s.scene.material.diffuse))
    result = fitters.fit(start, list(s.images))
    assert result.converged
    cut = next(p for p in result.parameters if p["name"] == "lights.0.spot_cutoff")
    # In vertex mode the edge is sampled at the vertices: the plateau is wider.
    assert abs(cut["value"] - true_cutoff) <= math.sqrt(12) * cut["stderr"] + 1e-9
    assert abs(cut["value"] - true_cutoff) < 1.0
    for p in result.parameters[:3]:
        assert rel_error(s, p) < 1e-6


def test_degenerate_scene_is_reported_and_gauge_held():
    s = data_synth.make("degenerate", size=(32, 32), views=2, seed=1)
    result = fitters.fit(s.scene, list(s.images))
    by_name = {p["name"]: p for p in result.parameters}
    assert by_name["material.shininess"]["identifiable"]
    assert rel_error(s, by_name["material.shininess"]) < 1e-6
    colour_and_k = [p for n, p in by_name.items() if n != "material.shininess"]
    assert all(not p["identifiable"] and p["stderr"] is None for p in colour_and_k)
    held = [p for p in colour_and_k if p["held"]]
    assert len(held) == 1 and held[0]["value"] == held[0]["start"]
    assert any("combination" in w and held[0]["name"] in w for w in result.warnings)
    # The one combination the images do determine is recovered: diffuse / k0.
    ratio = by_name["lights.0.diffuse[0]"]["value"] / by_name["lights.0.attenuation[0]"]["value"]
    true_ratio = truth(s, "lights.0.diffuse[0]") / truth(s, "lights.0.attenuation[0]")
    assert ratio == pytest.approx(true_ratio, rel=1e-6)


def test_saturated_ldr_pixels_are_censored():
    # Clamped scene with saturated highlights, written to 8-bit PNG: pixels at 1.0 only
    # say "at least this bright".  Fitting them as equalities would pull specular down.
    s = data_synth.make("extremes", size=(40, 40), views=3, seed=1, format="png")
    assert sum(np.mean(np.any(im >= 1.0, axis=2)) for im in s.images) > 0.01
    result = fitters.fit(s.scene, list(s.images))
    assert result.converged
    for p in result.parameters:
        if not p["name"].endswith("spot_cutoff"):
            assert rel_error(s, p) < 0.01, p  # 8-bit quantisation limits the accuracy


def test_uncertainty_is_calibrated_over_seeds():
    # 20 noisy draws of the same scene: the truth lies within 2 standard errors in about
    # 95% of (seed, parameter) cases.  Bounds from a binomial(200, 0.95) with slack for
    # correlation between parameters of one seed.
    s = data_synth.make("directional_emissive", size=(32, 32), views=2, seed=4)
    rng = np.random.default_rng(0)
    sigma = 0.01
    inside = []
    for _ in range(20):
        noisy = [im + rng.normal(0, sigma, im.shape).astype(np.float32) for im in s.images]
        result = fitters.fit(s.scene, noisy, max_steps=100)
        for p in result.parameters:
            inside.append(abs(p["value"] - truth(s, p["name"])) <= 2 * p["stderr"])
        assert result.stats.reduced_chi2 == pytest.approx(sigma**2, rel=0.1)
    assert 0.85 <= np.mean(inside) <= 1.0, np.mean(inside)


def test_free_auto_reports_what_it_cannot_determine():
    s = data_synth.make("directional_emissive", size=(32, 32), views=2, seed=1)
    scene = s.scene.replace(lights=s.truth.lights)  # known lights: the materials are fittable
    result = fitters.fit(scene, list(s.images), free="auto")
    names = {p["name"]: p for p in result.parameters}
    assert "material.diffuse[0]" in names and "lights.0.diffuse[0]" in names
    for p in result.parameters:
        if p["identifiable"]:
            assert abs(p["value"] - truth(s, p["name"])) <= 1e-6 * max(1, abs(truth(s, p["name"])))
    # Emission and material ambient x global ambient are both constant terms.
    assert not names["material.emission[0]"]["identifiable"]
    assert not names["material.ambient[0]"]["identifiable"]
    assert result.warnings


def test_bad_options_raise_clear_errors(spot):
    with pytest.raises(InvlightError, match="solver"):
        fitters.fit(spot.scene, list(spot.images), solver="newton")
    with pytest.raises(InvlightError, match="material.colour"):
        fitters.fit(spot.scene, list(spot.images), free=["material.colour"])
    with pytest.raises(InvlightError, match="images"):
        fitters.fit(spot.scene, list(spot.images)[:1])


@pytest.mark.slow  # six fits; run by .ci/run's second step (pytest -m slow)
def test_model_selection_finds_the_terms_the_images_need():
    # A point light with k2 = 0 and no specular highlight in truth: BIC keeps k1 and the
    # exponent-free model, and drops k2 and specular; on the full preset it keeps k2.
    from invlight import render

    s = data_synth.make("vertex_gl", size=(32, 32), views=2, seed=1, shading="fragment")
    light = s.truth.lights[0]
    k = np.array(light.attenuation, np.float64)
    k[2] = 0.0
    no_k2 = s.truth.replace(lights=(eqx.tree_at(lambda li: li.attenuation, light, k),
                                    *s.truth.lights[1:]))
    for truth_scene, k2_needed in [(s.truth, True), (no_k2, False)]:
        images = render(truth_scene, dtype=np.float64)
        start = s.scene.replace(free=("material.diffuse", "lights.0.attenuation"))
        start = start.replace(material=eqx.tree_at(lambda m: m.diffuse, truth_scene.material,
                                                   s.scene.material.diffuse))
        rows = {r["term"]: r for r in fitters.select_terms(start, images)}
        assert rows["k1"]["supported"]
        assert rows["k2"]["supported"] == k2_needed, rows["k2"]


@pytest.mark.parametrize("solver", ["dogleg", "gn", "bfgs"])
def test_every_least_squares_solver_recovers_a_simple_scene(solver):
    s = data_synth.make("directional_emissive", size=(24, 24), views=2, seed=1)
    result = fitters.fit(s.scene, list(s.images), solver=solver, max_steps=100)
    assert result.converged, result.stats
    for p in result.parameters:
        assert rel_error(s, p) < 1e-5, p
