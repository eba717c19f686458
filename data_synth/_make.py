"""Synthetic image sets: render a preset's truth, add the camera's noise, write the set.

    s = make("spot_sphere", seed=3, noise="gaussian:0.01")
    s.scene, s.truth, s.images      # starting guess, truth, noisy linear float32 images
    s.write("sets/spot")            # scene.json, mesh.ply, images/NNN.exr, truth.json

Everything random comes from `seed`: the starting guess from one stream, the noise from
another, so the same seed gives the same bytes and the guess does not change with the
noise.  The images are rendered once, with invlight's own renderer, in float64.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import shutil
import zlib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from invlight import (
    SHADINGS,
    InvlightError,
    Scene,
    View,
    check_free,
    render,
    save_scene,
    write_image,
)

from ._noise import NoiseSpec, apply_noise, clip, expose, parse_noise
from ._presets import PRESETS, Preset

__all__ = ["FORMATS", "SyntheticSet", "make", "perturb"]

FORMATS = {"exr": ".exr", "png": ".png", "tiff": ".tiff"}
_MAX_SIDE = 4096
_MAX_VIEWS = 256


# --- the starting guess ------------------------------------------------------------------------


def _factor(rng: np.random.Generator, lo: float, hi: float, size=None):
    """Random ratios in [lo, hi] or their reciprocals, log-uniform: a starting guess that is
    honestly off, never accidentally close."""
    magnitude = np.exp(rng.uniform(np.log(lo), np.log(hi), size))
    sign = rng.choice([-1.0, 1.0], size)
    return magnitude**sign


def _perturbed(field: str, value: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if field in ("emission", "ambient", "diffuse", "specular"):
        return value * _factor(rng, 1.15, 1.6, value.shape)
    if field == "attenuation":
        return value * _factor(rng, 1.25, 2.0, value.shape)
    if field in ("shininess", "spot_exponent"):
        f = float(_factor(rng, 1.2, 1.8))
        guess = value * f
        return guess if guess <= 128.0 else value / f
    if field == "spot_cutoff":
        step = rng.uniform(3.0, 6.0) * rng.choice([-1.0, 1.0])
        guess = value + step
        return guess if 0.0 <= guess <= 90.0 else value - step
    raise InvlightError(f"cannot make a starting guess for {field!r}: not a synthesis field")


def _moved(record, field: str, rng: np.random.Generator):
    old = np.asarray(getattr(record, field), np.float64)
    new = np.asarray(_perturbed(field, old, rng), np.float64)
    return eqx.tree_at(lambda r: getattr(r, field), record, new)


def perturb(scene: Scene, free, rng: np.random.Generator) -> Scene:
    """`scene` with each free group moved honestly off its value: colours by 15-60%,
    attenuation coefficients by 25-100%, shininess and exponent by 20-80% (within [0, 128]),
    the cutoff by 3-6 degrees (within [0, 90]); the other values unchanged.  A zero stays
    zero, so presets free only non-zero values."""
    free = check_free(free, len(scene.lights))
    records = {"material": scene.material, "light_model": scene.light_model}
    lights = list(scene.lights)
    for group in free:
        kind, *index, field = group.split(".")
        if kind == "lights":
            i = int(index[0])
            lights[i] = _moved(lights[i], field, rng)
        else:
            records[kind] = _moved(records[kind], field, rng)
    return scene.replace(
        material=records["material"], light_model=records["light_model"], lights=tuple(lights)
    )


# --- the set -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class SyntheticSet:
    """A synthetic image set in memory.

    `scene`: what scene.json holds (the starting guess for the free parameters, the truth
    for the rest); `truth`: the true scene (what truth.json holds); `images`: one float32
    linear (H, W, 3) image per view, after exposure, noise and clipping: exactly what is
    written, before any sRGB encoding and integer quantisation.
    """

    preset: str
    seed: int
    noise: NoiseSpec  # resolved for `format`
    format: str
    scene: Scene
    truth: Scene
    images: tuple[np.ndarray, ...]

    def write(self, out_dir, *, force: bool = False) -> Path:
        """Write the set into `out_dir` and return the path of its scene.json.

        Into an existing folder, a file the set would write over (its scene.json,
        truth.json, mesh or an image) is an InvlightError naming it, unless `force`: a set
        never replaces a user's files by surprise.

        The set is first written completely into a temporary folder beside `out_dir`, so
        a failure leaves no half-written set.  A new `out_dir` is then that folder, renamed;
        into an existing folder the files are moved one by one, the old scene.json removed
        first and the new one moved last, so that the folder never holds a scene.json whose
        files are not all there.  Other files are left alone, except images that an older
        set in the folder listed and this one does not.
        """
        out = Path(out_dir).absolute()
        if out.exists() and not out.is_dir():
            raise InvlightError(f"{out}: exists and is not a folder")
        if out.exists() and not force:
            targets = ["scene.json", "truth.json", self.scene.mesh_path]
            targets += [v.image for v in self.scene.views]
            for name in targets:
                if os.path.lexists(out / name):
                    raise InvlightError(
                        f"{out / name}: exists; synth writes over existing files only with "
                        "--force (force=True)"
                    )
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InvlightError(f"{out.parent}: cannot create ({e.strerror or e})") from None
        stage = out.parent / f".{out.name}.synth-{secrets.token_hex(4)}"
        try:
            stage.mkdir()
            self._write_files(stage)
            if out.exists():
                _move_into(stage, out)
            else:
                stage.rename(out)
        except OSError as e:
            raise InvlightError(f"{out}: cannot write the image set ({e})") from e
        finally:
            shutil.rmtree(stage, ignore_errors=True)
        return out / "scene.json"

    def _write_files(self, folder: Path) -> None:
        for view, image in zip(self.scene.views, self.images):
            write_image(folder / view.image, image, encoding=view.encoding, bits=self.noise.bits)
        save_scene(self.truth, folder / "truth.json", write_mesh=False)
        save_scene(self.scene, folder / "scene.json", write_mesh=True)


def _move_into(stage: Path, out: Path) -> None:
    old_images = _listed_images(out / "scene.json")
    (out / "scene.json").unlink(missing_ok=True)
    files = sorted(p for p in stage.rglob("*") if p.is_file())
    files.sort(key=lambda p: p.name == "scene.json")  # scene.json last
    new = {p.relative_to(stage) for p in files}
    for p in files:
        target = out / p.relative_to(stage)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(p, target)
    for rel in old_images - new:
        (out / rel).unlink(missing_ok=True)


def _listed_images(scene_json: Path) -> set[Path]:
    """The image files an existing scene.json names (inside its folder), for clean-up."""
    try:
        views = json.loads(scene_json.read_text(encoding="utf-8")).get("views", [])
        names = {Path(v["image"]) for v in views}
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return set()
    return {n for n in names if not n.is_absolute() and ".." not in n.parts}


# --- make --------------------------------------------------------------------------------------


def _preset(name) -> Preset:
    if isinstance(name, Preset):
        return name
    if not isinstance(name, str) or name not in PRESETS:
        raise InvlightError(
            f"unknown preset {name!r}; the presets are {', '.join(PRESETS)} "
            "(`invlight synth --list` describes them)"
        )
    return PRESETS[name]


def _size(size, preset: Preset) -> tuple[int, int]:
    if size is None:
        return preset.size
    given = size
    if isinstance(size, str):
        match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", size)
        size = (int(match[1]), int(match[2])) if match else ()
    ok = (
        isinstance(size, (tuple, list))
        and len(size) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size)
        and all(1 <= v <= _MAX_SIDE for v in size)
    )
    if not ok:
        raise InvlightError(
            f"size {given!r}: expected WIDTHxHEIGHT (e.g. 128x96), each in [1, {_MAX_SIDE}]"
        )
    return int(size[0]), int(size[1])


def _count(value, what: str, default: int, lo: int, hi: int) -> int:
    if value is None:
        return default
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or not (lo <= value <= hi)
    ):
        raise InvlightError(f"{what} {value!r}: expected a whole number in [{lo}, {hi}]")
    return int(value)


def _choice(value, what: str, default: str, choices) -> str:
    if value is None:
        return default
    if value not in choices:
        raise InvlightError(f"{what} {value!r}: expected one of {', '.join(choices)}")
    return value


def _render_truth(scene: Scene) -> list[np.ndarray]:
    # float64 when it can be had, without changing the process's JAX settings.
    with jax.enable_x64(True):
        images = render(scene, dtype=jnp.float64)
    return [np.asarray(image, np.float64) for image in images]


def make(
    preset,
    *,
    seed: int = 0,
    noise="none",
    views: int | None = None,
    size=None,
    format: str | None = None,
    shading: str | None = None,
) -> SyntheticSet:
    """Synthesize an image set of `preset` (a name in PRESETS).

    `noise` is a noise spec (see data_synth._noise) or a NoiseSpec; `views` the number of
    cameras, `size` (width, height) or "WxH", `format` "exr", "png" or "tiff" and `shading`
    "fragment" or "vertex" override the preset's defaults.  Raises InvlightError for any bad
    argument.
    """
    p = _preset(preset)
    seed = _count(seed, "seed", 0, 0, 2**63 - 1)
    spec = parse_noise(noise)
    n_views = _count(views, "views", p.views, 1, _MAX_VIEWS)
    width, height = _size(size, p)
    format = _choice(format, "format", p.format, FORMATS)
    spec = spec.resolve(format)

    truth = p.build(n_views, width, height)
    truth = expose(truth, spec.exposure)
    truth = truth.replace(
        shading=_choice(shading, "shading", truth.shading, SHADINGS),
        views=tuple(
            View(
                f"images/{k:03d}{FORMATS[format]}",
                width,
                height,
                v.view,
                v.projection,
                spec.encoding,
            )
            for k, v in enumerate(truth.views)
        ),
    )
    # Separate streams for the guess and the noise; the preset's name keeps two presets
    # at one seed from sharing draws.
    key = zlib.crc32(p.name.encode())
    guess = perturb(truth, truth.free, np.random.default_rng([seed, key, 0]))
    noise_rng = np.random.default_rng([seed, key, 1])

    images = []
    for clean in _render_truth(truth):
        noisy = apply_noise(clean, spec, noise_rng) if spec.noisy else clean
        images.append(np.asarray(clip(noisy, spec), np.float32))
        if not np.isfinite(images[-1]).all():
            raise InvlightError(f"preset {p.name!r}: the render has non-finite values")
    return SyntheticSet(p.name, seed, spec, format, guess, truth, tuple(images))
