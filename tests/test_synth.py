"""data_synth: presets, the camera's noise, and the image sets they write."""

import json

import numpy as np
import pytest

import data_synth
from data_synth import PRESETS, SyntheticSet, describe_presets, make, parse_noise
from data_synth._noise import NoiseSpec, apply_noise
from invlight import InvlightError
from invlight._render import render
from invlight._scene import FREE_FIELDS, check_free, load_images, load_scene, scene_to_dict

SMALL = dict(size=(32, 32), views=1, seed=1)  # JAX compiles per view: one keeps tests quick


def small(name):
    # The orthographic preset alternates orthographic and perspective views: it needs two.
    return {**SMALL, "views": 2} if name == "orthographic" else SMALL


BIG = dict(size=(128, 128), views=1, seed=5)  # 16k pixels: enough for noise statistics


# --- fixtures: one small set per preset, made and written once -------------------------------


@pytest.fixture(scope="module")
def small_sets(tmp_path_factory):
    """name -> (SyntheticSet, folder) for every preset, noise-free."""
    root = tmp_path_factory.mktemp("sets")
    out = {}
    for name in PRESETS:
        s = make(name, **small(name))
        out[name] = (s, s.write(root / name).parent)
    return out


@pytest.fixture(scope="module")
def big_clean():
    # HDR EXR (the preset's default), noise-free: the reference for the noise statistics.
    s = make("directional_emissive", **BIG)
    return s, [np.asarray(i, np.float64) for i in s.images]


def _files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _free_mask(scene):
    """scene_to_dict's values, split into those of free groups and the rest."""
    d = scene_to_dict(scene)
    free, fixed = {}, {k: v for k, v in d.items() if k not in ("material", "lights", "light_model")}
    for key in ("material", "light_model"):
        for field, value in d[key].items():
            (free if f"{key}.{field}" in scene.free else fixed)[f"{key}.{field}"] = value
    for i, light in enumerate(d["lights"]):
        for field, value in light.items():
            group = f"lights.{i}.{field}"
            (free if group in scene.free else fixed)[group] = value
    return free, fixed


# --- presets ---------------------------------------------------------------------------------


def test_there_are_at_least_six_presets_each_listed_on_one_line():
    lines = describe_presets()
    assert len(PRESETS) >= 6 and len(lines) == len(PRESETS)
    for line, name in zip(lines, PRESETS):
        assert line.split()[0] == name and "\n" not in line
        assert len(line.split(maxsplit=1)[1]) > 20  # a real description follows the name


def test_presets_free_every_parameter_and_use_every_kind_of_light():
    freed, kinds = set(), set()
    for p in PRESETS.values():
        scene = p.build(1, 8, 8)
        check_free(scene.free, len(scene.lights))
        freed |= {
            g.replace(g.split(".")[1], "<i>") if g.startswith("lights.") else g for g in scene.free
        }
        for light in scene.lights:
            w, cutoff = float(light.position[3]), float(light.spot_cutoff)
            kinds.add("directional" if w == 0 else "spot" if cutoff != 180 else "point")
    wanted = {f"material.{f}" for f in FREE_FIELDS["material"]}
    wanted |= {
        f"lights.<i>.{f}"
        for f in ("ambient", "diffuse", "specular", "attenuation", "spot_cutoff", "spot_exponent")
    }
    wanted |= {"light_model.ambient"}
    assert wanted <= freed, wanted - freed
    assert kinds == {"directional", "point", "spot"}
    shadings = {p.build(1, 8, 8).shading for p in PRESETS.values()}
    assert shadings == {"fragment", "vertex"}


@pytest.mark.parametrize("name", [n for n in PRESETS if n != "degenerate"])
def test_presets_respect_the_colour_gauge(name):
    # Material colour x light colour: never both free for the same term of the equation.
    free = PRESETS[name].build(1, 8, 8).free
    for field in ("ambient", "diffuse", "specular"):
        if f"material.{field}" in free:
            assert not any(g.startswith("lights.") and g.endswith(f".{field}") for g in free)
    if "light_model.ambient" in free:
        assert "material.ambient" not in free


def test_free_values_are_non_zero_so_a_relative_comparison_makes_sense():
    for p in PRESETS.values():
        free, _ = _free_mask(p.build(1, 8, 8))
        for group, value in free.items():
            assert np.all(np.asarray(value) != 0), (p.name, group)


# --- every preset writes a set the loader reads back -------------------------------------------


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_writes_a_set_that_loads_back(small_sets, name):
    s, folder = small_sets[name]
    assert isinstance(s, SyntheticSet)
    assert {p.name for p in folder.iterdir()} == {"scene.json", "truth.json", "mesh.ply", "images"}
    scene = load_scene(folder / "scene.json")
    truth = load_scene(folder / "truth.json")
    assert scene.free == truth.free == PRESETS[name].build(1, 8, 8).free
    check_free(scene.free, len(scene.lights))
    assert scene.shading == PRESETS[name].build(1, 8, 8).shading
    n = small(name)["views"]
    assert [(v.width, v.height) for v in scene.views] == [(32, 32)] * n
    assert [v["image"] for v in json.loads((folder / "scene.json").read_text())["views"]] == [
        f"images/{k:03d}.exr" for k in range(n)
    ]
    # EXR holds float32 exactly: the files are the images.
    for on_disk, image in zip(load_images(scene), s.images):
        assert image.dtype == np.float32 and image.shape == (32, 32, 3)
        np.testing.assert_array_equal(on_disk, image)
    # Noise-free images are invlight's render of truth.json, to float32 precision.
    for again, image in zip(render(truth, dtype=np.float64), s.images):
        np.testing.assert_allclose(image, again, rtol=1e-6, atol=1e-7)
    assert any(image.max() > 0.05 for image in s.images)


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_guess_is_off_in_every_free_parameter_and_true_elsewhere(small_sets, name):
    s, folder = small_sets[name]
    guess_free, guess_fixed = _free_mask(load_scene(folder / "scene.json"))
    true_free, true_fixed = _free_mask(load_scene(folder / "truth.json"))
    assert guess_fixed == true_fixed
    assert guess_free.keys() == true_free.keys() == set(s.truth.free)
    for group in true_free:
        guess, true = np.asarray(guess_free[group]), np.asarray(true_free[group])
        # Colours and coefficients move by 15% or more, the cutoff by 3 degrees or more.
        least = 3.0 if group.endswith("spot_cutoff") else 0.1 * np.abs(true)
        assert np.all(np.abs(guess - true) >= least), group


def test_the_noise_free_images_equal_render_of_the_truth_in_memory(small_sets):
    s, _ = small_sets["vertex_gl"]
    for again, image in zip(render(s.truth, dtype=np.float64), s.images):
        np.testing.assert_allclose(image, again, rtol=1e-6, atol=1e-7)


# --- reproducibility ---------------------------------------------------------------------------


@pytest.mark.parametrize("format", ["exr", "png", "tiff"])
def test_the_same_seed_gives_the_same_bytes(tmp_path, format):
    spec = "poisson:500,gaussian:0.01" + (",srgb" if format == "png" else "")
    kwargs = dict(noise=spec, format=format, size=(24, 16), views=1, seed=9)
    a, b = make("directional_emissive", **kwargs), make("directional_emissive", **kwargs)
    fa, fb = _files(a.write(tmp_path / "a").parent), _files(b.write(tmp_path / "b").parent)
    assert fa.keys() == fb.keys() and len(fa) == 4
    for key in fa:
        assert fa[key] == fb[key], key


def test_another_seed_gives_other_noise_and_another_guess(small_sets):
    s, _ = small_sets["spot_sphere"]
    a = make("spot_sphere", noise="gaussian:0.01", **SMALL)
    b = make("spot_sphere", noise="gaussian:0.01", **{**SMALL, "seed": 2})
    noise_a, noise_b = a.images[0] - s.images[0], b.images[0] - s.images[0]
    assert np.std(noise_a) > 0.005 and np.std(noise_b) > 0.005
    assert abs(np.corrcoef(noise_a.ravel(), noise_b.ravel())[0, 1]) < 0.1
    # The guess depends on the seed only, not on the noise.
    assert scene_to_dict(a.scene) == scene_to_dict(s.scene)
    assert scene_to_dict(b.scene) != scene_to_dict(s.scene)
    assert scene_to_dict(a.truth) == scene_to_dict(b.truth)


# --- measured noise statistics -------------------------------------------------------------------


def test_gaussian_noise_of_an_exr_set_has_the_stated_sigma(big_clean, tmp_path):
    _, clean = big_clean
    s = make("directional_emissive", noise="gaussian:0.02", **BIG)
    assert s.noise.clip is False  # EXR is HDR: negative noisy values are kept
    images = load_images(load_scene(s.write(tmp_path / "g")))
    noise = np.concatenate([(i - c).ravel() for i, c in zip(images, clean)])
    assert noise.size > 40_000
    assert abs(np.std(noise) / 0.02 - 1) < 0.05
    assert abs(np.mean(noise)) < 3 * 0.02 / np.sqrt(noise.size)
    assert (np.concatenate([i.ravel() for i in images]) < 0).any()


def test_poisson_variance_is_the_mean_over_the_photon_count(big_clean):
    _, clean = big_clean
    photons = 1000.0
    s = make("directional_emissive", noise=f"poisson:{photons:g}", **BIG)
    mean = np.concatenate([c.ravel() for c in clean])
    noise = np.concatenate([(i - c).ravel() for i, c in zip(s.images, clean)])
    lit = mean > 0.02
    # Binned by the clean value: the variance in each bin, against its mean value.
    edges = np.quantile(mean[lit], np.linspace(0, 1, 9))
    which = np.clip(np.searchsorted(edges, mean[lit], side="right") - 1, 0, 7)
    means = np.array([mean[lit][which == k].mean() for k in range(8)])
    variances = np.array([noise[lit][which == k].var() for k in range(8)])
    k = np.sum(means * variances) / np.sum(means * means)  # var = k mean, through the origin
    assert abs(k * photons - 1) < 0.1
    np.testing.assert_allclose(variances, k * means, rtol=0.25)
    assert np.all(noise[mean == 0] == 0)  # no light, no photons
    assert abs(np.mean(noise[lit])) < 0.002  # unbiased


def test_apply_noise_matches_the_spec_on_a_flat_patch():
    rng = np.random.default_rng(0)
    flat = np.full((256, 256, 3), 0.5)
    g = apply_noise(flat, parse_noise("gaussian:0.03"), rng) - flat
    assert abs(g.std() / 0.03 - 1) < 0.05
    p = apply_noise(flat, parse_noise("poisson:200"), rng)
    assert abs(p.var() / (0.5 / 200) - 1) < 0.05
    np.testing.assert_allclose(p * 200, np.round(p * 200), atol=1e-9)  # whole photon counts


# --- the camera: clipping, quantisation, encoding, exposure --------------------------------------


def test_ldr_integer_sets_are_clipped_and_quantised(tmp_path):
    s = make("extremes", noise="gaussian:0.05,bits:8", format="png", **SMALL)
    assert s.noise.clip and s.noise.bits == 8
    assert all(0 <= i.min() and i.max() <= 1 for i in s.images)
    assert any((i == 1).any() for i in s.images)  # the saturated highlights
    scene = load_scene(s.write(tmp_path / "ldr"))
    assert scene.views[0].image == "images/000.png"
    for on_disk, image in zip(load_images(scene), s.images):
        assert np.abs(on_disk - image).max() <= 0.5 / 255 + 1e-6
        np.testing.assert_array_equal(on_disk * 255, np.round(on_disk * 255))


def test_srgb_sets_store_encoded_values_and_read_back_linear(small_sets, tmp_path):
    clean, _ = small_sets["torus_points"]
    s = make("torus_points", noise="srgb,bits:16", format="tiff", **SMALL)
    scene = load_scene(s.write(tmp_path / "srgb"))
    assert {v.encoding for v in scene.views} == {"srgb"}
    assert scene.views[0].image.endswith(".tiff")
    for on_disk, image, hdr in zip(load_images(scene), s.images, clean.images):
        np.testing.assert_array_equal(image, np.clip(hdr, 0, 1))  # LDR: clipped, not noisy
        np.testing.assert_allclose(on_disk, image, atol=2e-4)


def test_exposure_scales_the_light_and_the_truth_says_so(small_sets):
    base, _ = small_sets["orthographic"]
    s = make("orthographic", noise="exposure:1.5", **small("orthographic"))
    for a, b in zip(s.images, base.images):
        np.testing.assert_allclose(a, 1.5 * b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(s.truth.lights[0].diffuse, 1.5 * base.truth.lights[0].diffuse)
    np.testing.assert_array_equal(s.truth.material.diffuse, base.truth.material.diffuse)
    for again, image in zip(render(s.truth, dtype=np.float64), s.images):
        np.testing.assert_allclose(image, again, rtol=1e-6, atol=1e-7)


def test_a_shading_override_is_written(tmp_path):
    s = make("directional_emissive", shading="vertex", size=(16, 16), views=1)
    assert s.truth.shading == s.scene.shading == "vertex"
    assert load_scene(s.write(tmp_path / "v")).shading == "vertex"


# --- writing: whole sets only --------------------------------------------------------------------


@pytest.mark.parametrize("into_existing", [False, True])
def test_a_failed_write_leaves_no_half_set(small_sets, tmp_path, monkeypatch, into_existing):
    s, _ = small_sets["degenerate"]
    original = data_synth._make.save_scene

    def failing(scene, path, **kwargs):
        # The images, the mesh and truth.json are written; scene.json, the last file, fails.
        if path.name == "scene.json":
            raise InvlightError(f"{path}: cannot write (disk full)")
        return original(scene, path, **kwargs)

    folder = tmp_path / "set"
    if into_existing:
        folder.mkdir()
        (folder / "notes.txt").write_text("mine")
    monkeypatch.setattr(data_synth._make, "save_scene", failing)
    with pytest.raises(InvlightError, match="disk full"):
        s.write(folder)
    # Neither a set nor its staging folder is left; other files are untouched.
    assert [p.name for p in tmp_path.iterdir()] == (["set"] if into_existing else [])
    if into_existing:
        assert [p.name for p in folder.iterdir()] == ["notes.txt"]


def test_writing_over_an_older_set_replaces_it(small_sets, tmp_path):
    folder = tmp_path / "set"
    make("degenerate", size=(16, 16), views=2).write(folder)
    (folder / "notes.txt").write_text("mine")
    s, _ = small_sets["degenerate"]
    with pytest.raises(InvlightError, match="scene.json: exists; synth writes over"):
        s.write(folder)
    s.write(folder, force=True)
    assert sorted(p.name for p in (folder / "images").iterdir()) == ["000.exr"]
    assert (folder / "notes.txt").read_text() == "mine"
    assert [x.name for x in tmp_path.iterdir()] == ["set"]
    assert load_scene(folder / "scene.json").views[0].width == 32


def test_a_set_can_be_written_into_the_current_empty_folder(small_sets, tmp_path, monkeypatch):
    s, _ = small_sets["degenerate"]
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    assert s.write(".") == tmp_path / "here" / "scene.json"
    assert load_scene(tmp_path / "here" / "scene.json").free == s.scene.free
    assert [x.name for x in tmp_path.iterdir()] == ["here"]


# --- errors ----------------------------------------------------------------------------------


def test_an_unknown_preset_is_a_clear_error():
    with pytest.raises(InvlightError, match=r"unknown preset 'sphere'.*spot_sphere"):
        make("sphere")


@pytest.mark.parametrize(
    "spec, message",
    [
        ("gauss:0.1", "unknown term 'gauss:0.1'"),
        ("gaussian", "gaussian needs a value"),
        ("gaussian:-1", "non-negative"),
        ("gaussian:abc", "non-negative finite number"),
        ("poisson:0", "positive"),
        ("poisson:nan", "positive"),
        ("bits:12", "bits must be 8 or 16"),
        ("gaussian:0.1,gaussian:0.2", "gaussian is given twice"),
        ("ldr,hdr", "clip is given twice"),
        ("none,poisson:10", "cannot be combined"),
        ("srgb:1", "takes no value"),
        ("", "empty"),
    ],
)
def test_a_bad_noise_spec_is_a_clear_error(spec, message):
    with pytest.raises(InvlightError, match=message) as info:
        parse_noise(spec)
    assert repr(spec) in str(info.value) and "expected" in str(info.value)


def test_good_noise_specs_parse_and_print_back():
    assert parse_noise("none") == NoiseSpec()
    spec = parse_noise(" Poisson:1000, gaussian:0.002 ,srgb,exposure:2,bits:16,ldr")
    assert spec == NoiseSpec(
        gaussian=0.002, photons=1000.0, exposure=2.0, bits=16, clip=True, encoding="srgb"
    )
    assert parse_noise(str(spec)) == spec
    assert parse_noise(spec) is spec


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(noise="bits:8"), "EXR images are 32-bit float"),
        (dict(noise="hdr", format="png"), "hdr needs EXR"),
        (dict(format="jpeg"), "format 'jpeg'"),
        (dict(size="32by32"), "WIDTHxHEIGHT"),
        (dict(size=(0, 32)), "WIDTHxHEIGHT"),
        (dict(views=0), "views 0"),
        (dict(seed=-1), "seed -1"),
        (dict(shading="flat"), "shading 'flat'"),
    ],
)
def test_bad_arguments_are_clear_errors(kwargs, message):
    with pytest.raises(InvlightError, match=message):
        make("spot_sphere", **kwargs)
