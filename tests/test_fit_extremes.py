"""Fits at the extremes of the model and of the data (issues #5 and #7), float64 and float32.

Each case is a small synthetic image set (2 views of 24x24 pixels, rendered noise-free in
float64 by invlight's own renderer unless the case adds noise) whose TRUE scene is one of
data_synth's presets with a value moved to an extreme, and a START scene that differs from
the truth only in the free parameters.  `fitters.fit(start, images)` must then either

- recover the truth: noise-free, every free scalar within 1e-6 relative in float64 and
  1e-3 in float32 (absolute, where the truth is 0: a range's end), the spot cutoff within
  the plateau the images allow (`sqrt(12) * stderr`, the fitter's own resolution); with
  noise, within 4 standard errors and with a reduced chi^2 that matches the noise; and
  report `stats["status"] == "converged"`;
- or say clearly that it could not: parameters reported `identifiable: false` with a
  warning naming them, a status other than "converged" with a warning, or an
  `InvlightError` with a one-line message.

Whatever the outcome, `result.to_json()` must serialise with `json.dumps(allow_nan=False)`
and hold finite numbers, not nulls, for every value (FitResult.to_json maps NaN and Inf to
null, which would hide them), and nothing may raise anything but InvlightError.

Each case says which it expects (`Case.expect`) and why (`Case.why`): "recover" (the
images determine every free parameter), "noisy" (the same, through noise), "plateau" (the
cutoff of a cone whose edge falls between pixels: recovered within its plateau or reported
not identifiable) and "unlit" (a cone that lights no pixel: the colour only that light
shows must be reported not identifiable).  Three tests run on each (case, dtype), sharing
one fit (`_outcome` caches it): `test_fit_json_is_finite`, `test_fit_values` (recovery or
honest report) and `test_fit_status`.  A failure caused by a known bug in `fitters` is
kept as `xfail(strict=True)` with the bug in its reason (`_BUGS`): when the bug is fixed,
the strict xfail fails and the mark must go.

Compiling a fit costs a few seconds; a fit whose start Scene is the very object of an
earlier one (same free list, same fixed values, same shapes) reuses its compiled step, so
the range-end cases share theirs (`_family_m_start`).  The default run keeps one case of
every category, in one dtype (`Case.default`); the rest is marked slow (`pytest -m slow`).

The last tests are about scene.json itself: huge finite numbers are rejected by the loader
with the JSON path of the number, and the largest accepted ones load and fit finitely.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import fitters
import invlight
from data_synth._noise import expose
from data_synth._presets import PRESETS
from invlight import InvlightError, Light, Material, View, orbit, perspective
from invlight._records import MAX_MAGNITUDE

DTYPES = ("float64", "float32")
TOL = {"float64": 1e-6, "float32": 1e-3}  # noise-free recovery, relative
SIZE, VIEWS = (24, 24), 2
N_SIGMA = 4.0  # noisy cases: the truth within this many standard errors


# --- building scenes ---------------------------------------------------------------------------


@functools.cache
def _preset(name: str):
    return PRESETS[name].build(VIEWS, *SIZE)


def _with(record, **values):
    """`record` with fields replaced by float64 NumPy values (tree_at: no range checks)."""
    for field, value in values.items():
        record = eqx.tree_at(lambda r: getattr(r, field), record, np.asarray(value, np.float64))
    return record


def _scene(scene, free, material=None, light=None, **replace):
    """`scene` with material and light 0 fields set, and `free` as its free list."""
    s = scene.replace(free=tuple(free), **replace)
    if material:
        s = s.replace(material=_with(s.material, **material))
    if light:
        s = s.replace(lights=(_with(s.lights[0], **light), *s.lights[1:]))
    return s


def _render(scene) -> list[np.ndarray]:
    with jax.enable_x64(True):
        return [np.asarray(im, np.float64) for im in invlight.render(scene, dtype=jnp.float64)]


@dataclasses.dataclass(frozen=True)
class Setup:
    truth: object  # Scene
    start: object  # Scene
    images: tuple
    sigma: float = 0.0  # the images' gaussian noise


def _setup(truth, start) -> Setup:
    """The case of fitting `start` to noise-free float64 renders of `truth`."""
    return Setup(truth, start, tuple(_render(truth)))


def _in_cone(scene) -> list[int]:
    """How many covered pixels of each view lie inside light 0's cone and face it (by the
    G-buffer's geometry, no rendering): the pixels its light can reach."""
    light = scene.lights[0]
    L = np.asarray(light.position, np.float64)[:3]
    axis = np.asarray(light.spot_direction, np.float64)
    axis = axis / np.linalg.norm(axis)
    out = []
    for gb in invlight.gbuffers(scene):
        to_point = gb.position_world - L
        cos = to_point @ axis / np.linalg.norm(to_point, axis=1)
        facing = np.sum(gb.normal_world * -to_point, axis=1) > 0
        out.append(int(np.sum((cos >= np.cos(np.radians(float(light.spot_cutoff)))) & facing)))
    return out


# The spot_sphere preset (a sphere on a ground plane, one spotlight 2.2 above the ground:
# cutoff 40, exponent 6, k = (0.5, 0.2, 0.08), light and global ambient, local viewer, HDR;
# material diffuse (0.7, 0.5, 0.3), specular 0.6, shininess 24) is the base of most cases.
_DIFFUSE0 = (0.9, 0.6, 0.4)
_SPECULAR0 = (0.8, 0.75, 0.7)

# Family M: material and spot exponent, one start for the four range-end truths.
_FREE_M = ("material.diffuse", "material.specular", "material.shininess", "lights.0.spot_exponent")


@functools.cache
def _family_m_start():
    return _scene(
        _preset("spot_sphere"),
        _FREE_M,
        material=dict(diffuse=_DIFFUSE0, specular=_SPECULAR0, shininess=30.0),
        light=dict(spot_exponent=20.0),
    )


def _family_m(material=None, light=None) -> Setup:
    truth = _scene(_preset("spot_sphere"), _FREE_M, material=material, light=light)
    return _setup(truth, _family_m_start())


_FREE_K = ("material.diffuse", "lights.0.attenuation")


def _falloff(k_true, k_start) -> Setup:
    truth = _scene(_preset("spot_sphere"), _FREE_K, light=dict(attenuation=k_true))
    start = _scene(
        truth, _FREE_K, material=dict(diffuse=_DIFFUSE0), light=dict(attenuation=k_start)
    )
    return _setup(truth, start)


# The 1-degree cone: a spotlight 30 above the ground pointing straight down at (1.8, 0, 0)
# lights a disc of radius 0.52: 10 and 6 covered pixels of the two views.  Unattenuated,
# exponent 0.
_NARROW = dict(
    position=(1.8, 30.0, 0.0, 1.0),
    spot_direction=(0.0, -1.0, 0.0),
    spot_cutoff=1.0,
    spot_exponent=0.0,
    attenuation=(1.0, 0.0, 0.0),
)


def _cutoff(light, start_cutoff, free=("material.diffuse", "lights.0.spot_cutoff")) -> Setup:
    truth = _scene(_preset("spot_sphere"), free, light=light)
    material = dict(diffuse=_DIFFUSE0) if "material.diffuse" in free else None
    start = _scene(truth, free, material=material, light=dict(spot_cutoff=start_cutoff))
    return _setup(truth, start)


def _grazing() -> Setup:
    # Cameras 0.026 above the ground plane (elevation 0.25 degrees, 6 away): the ground is
    # seen edge-on, at angles of a degree or less, in the rows just below the horizon.
    proj = perspective(45.0, SIZE[0] / SIZE[1], 0.5, 24.0)
    views = tuple(
        View("images/0.exr", *SIZE, v, proj) for v in orbit(VIEWS, (0.0, 0.0, 0.0), 6.0, 0.25, 20.0)
    )
    free = ("material.diffuse", "material.specular", "material.shininess")
    truth = _scene(_preset("spot_sphere"), free, views=views)
    start = _scene(
        truth, free, material=dict(diffuse=_DIFFUSE0, specular=_SPECULAR0, shininess=30.0)
    )
    return _setup(truth, start)


def _close_light() -> Setup:
    # A point light 1e-3 above the ground at (0.9, 0, 0.9): the ground is lit at grazing
    # incidence (n.VP = 1e-3 / d), the distance to the surface is 1e-3 at the light's foot.
    free = ("material.diffuse", "material.specular", "material.shininess", "lights.0.attenuation")
    truth = _scene(
        _preset("spot_sphere"), free, light=dict(position=(0.9, 1e-3, 0.9, 1.0), spot_cutoff=180.0)
    )
    start = _scene(
        truth,
        free,
        material=dict(diffuse=_DIFFUSE0, specular=_SPECULAR0, shininess=30.0),
        light=dict(attenuation=(0.7, 0.3, 0.05)),
    )
    return _setup(truth, start)


def _dark() -> Setup:
    # Exposure 0.01: the mean covered pixel is ~0.0035, below the read noise (sigma 0.005).
    sigma = 0.005
    s = data_synth.make(
        "directional_emissive",
        size=SIZE,
        views=VIEWS,
        seed=4,
        noise=f"exposure:0.01,gaussian:{sigma}",
    )
    return dataclasses.replace(Setup(s.truth, s.scene, s.images), sigma=sigma)


def _saturated() -> Setup:
    # The extremes preset (clamped, LDR; light colours above 1) exposed 10x, its shininess
    # 64 (off the range's end, which shininess_128 covers): most pixels the light reaches
    # have a channel at the clip level 1, which the fitter censors ("at least this bright").
    free = ("material.diffuse", "material.specular", "material.shininess")
    truth = _scene(expose(_preset("extremes"), 10.0), free, material=dict(shininess=64.0))
    start = _scene(
        truth,
        free,
        material=dict(diffuse=(0.6, 0.5, 0.45), specular=(1.0, 0.95, 0.9), shininess=90.0),
    )
    return _setup(truth, start)


_FREE_FAR = (
    "material.diffuse",
    "material.specular",
    "material.shininess",
    "lights.0.spot_exponent",
    "lights.0.attenuation",
)
_TRUTH_FAR = dict(
    material=dict(diffuse=(0.2,) * 3, specular=(0.2,) * 3, shininess=10.0),
    light=dict(spot_exponent=40.0),
)


def _far(free, material=None, light=None) -> Setup:
    """The far-start truth (colours 0.2, shininess 10, exponent 40) from the far end."""
    truth = _scene(_preset("spot_sphere"), free, **_TRUTH_FAR)
    return _setup(truth, _scene(truth, free, material=material, light=light))


def _far_all() -> Setup:
    return _far(
        _FREE_FAR,
        material=dict(diffuse=(1.0,) * 3, specular=(1.0,) * 3, shininess=128.0),
        light=dict(spot_exponent=0.0, attenuation=(5.0, 2.0, 0.8)),
    )


# --- the cases ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    build: Callable[[], Setup]
    expect: str  # "recover", "noisy", "plateau" or "unlit" (see `test_fit_values`)
    why: str
    default: tuple[str, ...] = ()  # the dtypes in the default run; the rest is slow


CASES = [
    # -- shininess: the ends of [0, 128] (1 here: 0 drops the highlight term altogether).
    Case(
        "shininess_1",
        lambda: _family_m(material=dict(shininess=1.0)),
        "recover",
        "a highlight as broad as the diffuse term: correlated with it, still determined",
    ),
    Case(
        "shininess_128",
        lambda: _family_m(material=dict(shininess=128.0)),
        "recover",
        "the range's upper end: the sin transform is flat there, the value still reachable",
        default=("float32",),
    ),
    # -- spot exponent
    Case(
        "exponent_0",
        lambda: _family_m(light=dict(spot_exponent=0.0)),
        "recover",
        "a flat cone, the range's lower end (0^0 = 1 on the axis)",
        default=DTYPES,
    ),
    Case(
        "exponent_128",
        lambda: _family_m(light=dict(spot_exponent=128.0)),
        "recover",
        "cos^128: the light falls to 14% 10 degrees off the axis; the upper end",
    ),
    # -- spot cutoff, started 5 degrees off
    Case(
        "cutoff_1",
        lambda: _cutoff(_NARROW, 6.0),
        "recover",
        "a 1-degree cone lighting 16 pixels: the cutoff within its plateau (stderr ~0.02 deg)",
        default=("float32",),
    ),
    Case(
        "cutoff_1_alone",
        lambda: _cutoff(_NARROW, 6.0, free=("lights.0.spot_cutoff",)),
        "recover",
        "the same with the cutoff the only free parameter",
    ),
    Case(
        "cutoff_1_lights_no_pixel",
        lambda: _cutoff(
            dict(_NARROW, position=(0.0, 7.0, 0.0, 1.0), spot_direction=(0.0, -1.0, 0.0)), 6.0
        ),
        "unlit",
        "a 1-degree cone on the sphere's top, 5.4 away: a disc of radius 0.09, between pixel "
        "centres, so no pixel is lit (the 6-degree start lights some): the images say only "
        "that the cutoff is small, and nothing of the diffuse colour the light would show",
    ),
    Case(
        "cutoff_89.9",
        lambda: _cutoff(
            dict(
                position=(0.3, 1.4, 2.2, 1.0), spot_direction=(0.0, -0.35, -1.0), spot_cutoff=89.9
            ),
            84.9,
        ),
        "plateau",
        "a half-space of light pointing almost horizontally: the 89.9 and 90 edges are 0.002 "
        "apart near the light, far below a pixel, so the images bound the cutoff only from "
        "below (its plateau reaches 90)",
    ),
    # -- attenuation
    Case(
        "attenuation_constant",
        lambda: _falloff((1.0, 0.0, 0.0), (1.5, 0.1, 0.05)),
        "recover",
        "k1 = k2 = 0 (GL's default): two coefficients at their lower end",
    ),
    Case(
        "attenuation_k2_50",
        lambda: _falloff((0.5, 0.2, 50.0), (0.8, 0.3, 30.0)),
        "recover",
        "k2 d^2 is over 99% of the denominator (pixels <= 0.09): k0 and k1 are second-order, "
        "yet the column-normalised Jacobian's condition number is only ~100",
        default=("float64",),
    ),
    # -- the images' brightness
    Case(
        "dark",
        _dark,
        "noisy",
        "signal below the noise floor: mean pixel 0.0035, gaussian sigma 0.005",
        default=DTYPES,
    ),
    Case(
        "saturated_ldr",
        _saturated,
        "recover",
        "most lit pixels clipped at 1 (censored): the colours from the few unclipped ones",
        default=("float64",),
    ),
    # -- geometry
    Case(
        "grazing_views",
        _grazing,
        "recover",
        "cameras 0.026 above the ground plane: the ground seen edge-on",
        default=("float32",),
    ),
    Case(
        "light_1e-3_from_surface",
        _close_light,
        "recover",
        "a point light 1e-3 above the ground: grazing incidence, d -> 1e-3",
        default=("float64",),
    ),
    # -- starts at the far end of every range
    Case(
        "far_start_everything",
        _far_all,
        "recover",
        "shininess 128 (truth 10), exponent 0 (40), colours 1.0 (0.2), attenuation 10x",
        default=("float32",),
    ),
    Case(
        "far_start_shininess",
        lambda: _far(("material.specular", "material.shininess"), material=dict(shininess=128.0)),
        "recover",
        "shininess from 128 to 10: the start's highlight is a twelfth as wide",
    ),
    Case(
        "far_start_exponent",
        lambda: _far(("material.diffuse", "lights.0.spot_exponent"), light=dict(spot_exponent=0.0)),
        "recover",
        "exponent from 0 (flat cone) to 40",
    ),
    Case(
        "far_start_colours",
        lambda: _far(
            ("material.ambient", "material.diffuse", "material.specular"),
            material=dict(ambient=(1.0,) * 3, diffuse=(1.0,) * 3, specular=(1.0,) * 3),
        ),
        "recover",
        "every material colour from 1.0; the truth's ambient is 0.35/0.3/0.25, diffuse and "
        "specular 0.2",
    ),
    Case(
        "far_start_attenuation_100x_high",
        lambda: _falloff((0.5, 0.2, 0.08), (50.0, 20.0, 8.0)),
        "recover",
        "k 100 times the truth: the start is 100 times too dark",
    ),
    Case(
        "far_start_attenuation_100x_low",
        lambda: _falloff((0.5, 0.2, 0.08), (0.005, 0.002, 0.0008)),
        "recover",
        "k a hundredth of the truth: the start is 100 times too bright",
    ),
]
_BY_NAME = {c.name: c for c in CASES}

# Known bugs in fitters, by (case, dtype), for each test; the reasons say what goes wrong
# and why.  (Fixed since this matrix was written: the cutoff alone crashed with a
# TypeError; range-end truths ended at max_steps or, with an absolute cost tolerance,
# 1e-6 short; the colours' linear start landed on a bound, where the transform is flat;
# a cone lighting no pixel was analysed on the smoothed edge, and its colour called measured;
# k2 = 50 in float32 ended with k0 at its bound 0 until the products were rewritten (the
# colours' derivatives from basis images, one product per channel: other float32
# rounding; which part made the difference was not pinned down).)
_BUGS: dict[str, dict[tuple[str, str], tuple[str, type | None]]] = {
    "json": {},
    "values": {},
    "status": {},
}


def _bug(test: str, case: str, dtypes, reason: str, raises=None) -> None:
    for dtype in dtypes:
        _BUGS[test][(case, dtype)] = (reason, raises)


_bug(
    "values",
    "saturated_ldr",
    ["float32"],
    "fitters: in float32 material.specular[0] stays at its start 1.0 (truth 0.8) and the "
    "fit reports 'converged' after 10 steps: red highlights are clipped, so its gradient "
    "is below float32's resolution of the cost (float64 recovers it)",
)


def _params(test: str):
    out = []
    for case in CASES:
        for dtype in DTYPES:
            marks = [] if dtype in case.default else [pytest.mark.slow]
            if (case.name, dtype) in _BUGS[test]:
                reason, raises = _BUGS[test][(case.name, dtype)]
                marks.append(pytest.mark.xfail(strict=True, reason=reason, raises=raises))
            out.append(pytest.param(case.name, dtype, marks=marks, id=f"{case.name}-{dtype}"))
    return out


# --- running a case once -----------------------------------------------------------------------

_SETUPS: dict[str, Setup] = {}
_OUTCOMES: dict[tuple[str, str], tuple[str, object]] = {}


def _built(name: str) -> Setup:
    if name not in _SETUPS:
        _SETUPS[name] = _BY_NAME[name].build()
    return _SETUPS[name]


def _outcome(name: str, dtype: str):
    """("fit", FitResult) or ("error", InvlightError); any other exception is re-raised,
    every time it is asked for."""
    key = (name, dtype)
    if key not in _OUTCOMES:
        s = _built(name)
        try:
            _OUTCOMES[key] = (
                "fit",
                fitters.fit(s.start, list(s.images), dtype=dtype),
            )
        except InvlightError as e:
            _OUTCOMES[key] = ("error", e)
        except Exception as e:  # a crash: kept, and raised again below
            _OUTCOMES[key] = ("crash", e)
    kind, value = _OUTCOMES[key]
    if kind == "crash":
        raise value
    return kind, value


def _truth(scene, name: str) -> float:
    return fitters.Parameter.named(name).get(scene)


def _finite(x) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def _numbers(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _numbers(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from _numbers(v)
    elif not isinstance(tree, (bool, str)):
        yield tree


# --- the tests ---------------------------------------------------------------------------------


def test_the_cases_are_what_they_say():
    """The premises of the default cases, checked on their images and geometry (no fits)."""
    assert all(n > 5 for n in _in_cone(_built("cutoff_1").truth))  # some pixels are lit
    saturated = _built("saturated_ldr")
    for image in saturated.images:  # over half of all covered pixels are clipped
        covered = image.sum(-1) > 0
        assert np.sum(np.any(image >= 1.0, -1)) > 0.5 * np.sum(covered)
    dark = _built("dark")  # the mean signal is below the noise (whose mean is 0)
    assert np.mean(np.concatenate([im[im.sum(-1) != 0] for im in dark.images])) < dark.sigma
    for v in _built("grazing_views").truth.views:
        assert 0 < (-v.view[:3, :3].T @ v.view[:3, 3])[1] < 0.03  # the camera's height


@pytest.mark.slow
def test_the_slow_cases_are_what_they_say():
    unlit = _built("cutoff_1_lights_no_pixel")
    assert _in_cone(unlit.truth) == [0] * VIEWS
    assert all(n > 5 for n in _in_cone(unlit.start))


@pytest.mark.parametrize("name, dtype", _params("json"))
def test_fit_json_is_finite(name, dtype):
    kind, result = _outcome(name, dtype)
    if kind == "error":
        assert "\n" not in str(result) and str(result), result
        return
    data = json.loads(json.dumps(result.to_json(), allow_nan=False))
    # to_json writes NaN and Inf as null: every number must be there and finite.
    for p, q in zip(result.parameters, data["parameters"]):
        for key in ("value", "start"):
            assert _finite(p[key]) and _finite(q[key]), (key, p, q)
        assert q["stderr"] is None or (_finite(q["stderr"]) and q["stderr"] >= 0), q
    for section in ("material", "lights", "light_model"):
        assert all(_finite(x) for x in _numbers(data[section])), data[section]
    for key in ("rmse", "chi2", "reduced_chi2", "aic", "bic", "seconds"):
        assert _finite(data["stats"][key]), (key, data["stats"][key])
    assert isinstance(data["stats"]["steps"], int)
    assert len(data["parameters"]) == len(result.parameters)


@pytest.mark.parametrize("name, dtype", _params("values"))
def test_fit_values(name, dtype):
    """recover: every free scalar identifiable and within TOL (cutoff: its plateau);
    noisy: within N_SIGMA stderr, reduced chi^2 = sigma^2 within 20%;
    plateau: as recover, but the cutoff may instead be reported not identifiable;
    unlit: the diffuse colour only this light shows is reported not identifiable, and the
    cutoff either so or with a plateau that holds the truth (or an InvlightError)."""
    case, s = _BY_NAME[name], _built(name)
    kind, result = _outcome(name, dtype)
    if kind == "error":
        assert case.expect == "unlit", f"{name}: InvlightError {result}"
        assert "lights.0" in str(result), result
        return
    by_name = {p["name"]: p for p in result.parameters}
    for p in result.parameters:
        t, v = _truth(s.truth, p["name"]), p["value"]
        cutoff = p["name"].endswith("spot_cutoff")
        if case.expect == "unlit":
            if p["name"].startswith("material.diffuse"):
                assert not p["identifiable"] and p["stderr"] is None, p
                assert any(p["name"] in w for w in result.warnings), result.warnings
            elif p["identifiable"]:
                assert abs(v - t) <= math.sqrt(12) * p["stderr"] + 1e-9, p
            continue
        if cutoff and case.expect == "plateau" and not p["identifiable"]:
            assert any(p["name"] in w for w in result.warnings), result.warnings
            continue
        assert p["identifiable"], p
        if case.expect == "noisy":
            assert p["stderr"] is not None and abs(v - t) <= N_SIGMA * p["stderr"], (p, t)
        elif cutoff:
            # Known to the resolution of the images: the width of the search's plateau.
            assert abs(v - t) <= math.sqrt(12) * p["stderr"] + 1e-9, (p, t)
            assert p["stderr"] < 0.05, p
        else:
            assert abs(v - t) <= TOL[dtype] * (abs(t) or 1.0), (p, t, abs(v - t) / (abs(t) or 1.0))
    if case.expect == "noisy":
        assert result.stats.reduced_chi2 == pytest.approx(s.sigma**2, rel=0.2)
    assert by_name  # the fit had free parameters


@pytest.mark.parametrize("name, dtype", _params("status"))
def test_fit_status(name, dtype):
    """A fit that recovers the truth says "converged"; one that cannot says why."""
    case = _BY_NAME[name]
    kind, result = _outcome(name, dtype)
    if kind == "error":
        return  # checked by test_fit_values
    if not result.converged:
        assert any(result.status.name in w for w in result.warnings), result.warnings
    if case.expect == "unlit":
        assert result.warnings, "a light that reaches no pixel must be reported"
    else:
        assert result.converged, (result.status, result.warnings)


# --- scene.json with huge finite numbers ------------------------------------------------------
#
# Decided per field.  Every colour, attenuation coefficient, light position and direction
# component and view or projection matrix entry must lie within +-MAX_MAGNITUDE (1e15, the
# bound the mesh's coordinates already had): the model and the fitter square these numbers
# (distances, the fitter's transforms, residuals), in float32 too, and 1e15 squared (1e30)
# leaves float32 room (3.4e38) for sums over millions of pixels.  So does a positional
# light's place xyz/w, and the largest attenuation coefficient must be at least 1e-15 (the
# light would otherwise be over 1e15 times its colours).  Shininess, exponent and cutoff
# keep their GL ranges.  Before this, 1e300 crashed the fit (OverflowError in the
# transform, LinAlgError in the SVD) or was called a "singular" matrix.

_HUGE = [  # (where in scene.json, the value, what the message must name)
    (("lights", 0, "position", 0), 1e300, "lights[0].position[0]"),
    (("lights", 0, "position", 3), 1e-300, "lights[0].position"),  # xyz / w = 1e300
    (("lights", 0, "spot_direction", 2), -1e300, "lights[0].spot_direction[2]"),
    (("lights", 0, "diffuse", 1), 1e300, "lights[0].diffuse[1]"),
    (("lights", 0, "attenuation", 2), 1e300, "lights[0].attenuation[2]"),
    (("lights", 0, "attenuation"), [1e-300, 0.0, 0.0], "lights[0].attenuation"),
    (("material", "diffuse", 0), 1e300, "material.diffuse[0]"),
    (("material", "emission", 2), 1.0000001e15, "material.emission[2]"),
    (("light_model", "ambient", 0), 1e300, "light_model.ambient[0]"),
    (("views", 0, "view", 0, 3), 1e300, "views[0].view[0][3]"),
    (("views", 1, "view", 1, 1), -1e300, "views[1].view[1][1]"),
    (("views", 0, "projection", 0, 0), 1e300, "views[0].projection[0][0]"),
    (("material", "shininess"), 1e300, "material.shininess: must lie in [0, 128]"),
]


@pytest.fixture(scope="module")
def written_set(tmp_path_factory):
    """A small spot_sphere image set on disk: (scene.json path, its parsed JSON)."""
    s = data_synth.make("spot_sphere", size=(24, 24), views=2, seed=0)
    path = s.write(tmp_path_factory.mktemp("huge") / "set")
    return path, json.loads(path.read_text())


def _edited(written_set, where, value):
    path, data = written_set
    data = json.loads(json.dumps(data))
    parent = data
    for key in where[:-1]:
        parent = parent[key]
    parent[where[-1]] = value
    out = path.parent / "edited.json"
    out.write_text(json.dumps(data))
    return out


@pytest.mark.parametrize("where, value, named", _HUGE, ids=[h[2].split(":")[0] for h in _HUGE])
def test_huge_numbers_in_scene_json_are_rejected_where_they_are(written_set, where, value, named):
    path = _edited(written_set, where, value)
    with pytest.raises(InvlightError) as info:
        invlight.load_scene(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {named}"), message
    assert "\n" not in message
    if "shininess" not in named:
        assert "1e+15" in message or "1e-15" in message, message


def test_huge_numbers_are_rejected_by_the_records_too():
    with pytest.raises(ValueError, match=r"Material.diffuse.*1e\+15"):
        Material(diffuse=(1e300, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"Light.position.*x/w"):
        Light(position=(1.0, 0.0, 0.0, 1e-300))
    with pytest.raises(ValueError, match=r"Light.attenuation.*1e-15"):
        Light(attenuation=(1e-20, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"Light.spot_direction.*1e\+15"):
        Light(spot_direction=(0.0, 0.0, -1e16))
    # The limits themselves are accepted.
    Light(position=(MAX_MAGNITUDE, 0.0, 0.0, 1.0), attenuation=(MAX_MAGNITUDE, 0.0, 1e-15))
    Material(emission=(MAX_MAGNITUDE, 0.0, 0.0))


_LARGEST = [  # values at the limit, accepted: the scene loads and fits finitely
    ("free-colour-start", ("material", "diffuse", 0), MAX_MAGNITUDE),
    ("free-k2-start", ("lights", 0, "attenuation", 2), MAX_MAGNITUDE),
    ("light-far-away", ("lights", 0, "position", 0), MAX_MAGNITUDE),
    ("spot-direction", ("lights", 0, "spot_direction", 0), -MAX_MAGNITUDE),
    ("light-colour", ("lights", 0, "diffuse", 0), MAX_MAGNITUDE),
    ("tiny-k", ("lights", 0, "attenuation"), [1e-15, 0.0, 0.0]),
    ("fixed-emission", ("material", "emission", 0), MAX_MAGNITUDE),
]


def _largest_params():
    out = []
    for name, where, value in _LARGEST:
        for dtype in DTYPES:
            default = name == "free-colour-start" and dtype == "float32"
            marks = [] if default else [pytest.mark.slow]
            out.append(pytest.param(where, value, dtype, marks=marks, id=f"{name}-{dtype}"))
    return out


@pytest.mark.parametrize("where, value, dtype", _largest_params())
def test_the_largest_accepted_numbers_fit_finitely(written_set, where, value, dtype):
    scene = invlight.load_scene(_edited(written_set, where, value))
    try:
        # (Not the preset's free list, whose cutoff anneals: these fits only need to run.)
        result = fitters.fit(scene, dtype=dtype, max_steps=5, free=_FREE_K)
    except InvlightError as e:  # e.g. a light so far away that it shows nothing
        assert "\n" not in str(e)
        return
    data = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert all(_finite(p["value"]) for p in data["parameters"]), data["parameters"]
    for section in ("material", "lights", "light_model"):
        assert all(_finite(x) for x in _numbers(data[section])), data[section]
    assert _finite(data["stats"]["rmse"]), data["stats"]
