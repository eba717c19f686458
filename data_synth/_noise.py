"""The camera: exposure, sensor noise, clipping, encoding and quantisation, from one string.

A noise spec is a comma-separated list of terms, each at most once (order does not matter;
the stages always run in the order below)::

    none                 no noise (the default; may not be combined with noise terms)
    gaussian:SIGMA       add N(0, SIGMA^2) to every linear value (read noise), SIGMA >= 0
    poisson:PHOTONS      shot noise: value = Poisson(PHOTONS * value) / PHOTONS, PHOTONS > 0
                         (the photon count that a linear value of 1 collects)
    exposure:SCALE       scale the light reaching the camera by SCALE > 0
    bits:8 | bits:16     quantisation of PNG/TIFF files (default 8 for PNG, 16 for TIFF)
    ldr | hdr            clip to [0, 1] or keep values as they are (default: EXR hdr,
                         PNG/TIFF ldr; integer files cannot hold hdr values)
    linear | srgb        the files' encoding (default linear)

for example ``gaussian:0.01``, ``poisson:1000,gaussian:0.002,srgb``.  The stages, all
reproducible from the random generator passed in:

    exposure -> shot noise -> read noise -> clipping (ldr) -> encoding + quantisation

Exposure is applied to the scene, not to the image (see `expose`): the lighting equation is
linear in emission, global ambient and the light colours, so a camera that collects SCALE
times the light sees exactly the scene whose light-side colours are SCALE times larger, and
with a clamping light model GL's saturation then happens at the right place.  Encoding and
quantisation happen when the image is written (`invlight._image.write_image`).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import numpy as np

from invlight import InvlightError

__all__ = ["GRAMMAR", "NoiseSpec", "apply_noise", "clip", "expose", "parse_noise"]

GRAMMAR = (
    "a comma-separated list of: none, gaussian:SIGMA, poisson:PHOTONS, exposure:SCALE, "
    "bits:8|16, ldr|hdr, linear|srgb (e.g. 'gaussian:0.01' or 'poisson:1000,srgb')"
)


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """A camera model.  `None` fields take the image format's defaults (see `resolve`)."""

    gaussian: float = 0.0  # read-noise standard deviation, in linear units
    photons: float | None = None  # photons collected at linear value 1; None: no shot noise
    exposure: float = 1.0
    bits: int | None = None  # 8 or 16 for PNG/TIFF
    clip: bool | None = None  # True: LDR (clip to [0, 1]); False: HDR
    encoding: str = "linear"

    @property
    def noisy(self) -> bool:
        return self.gaussian > 0.0 or self.photons is not None

    def resolve(self, format: str) -> NoiseSpec:
        """This spec with the defaults of image `format` ("exr", "png" or "tiff") filled in,
        or an InvlightError where the two are incompatible."""
        if format == "exr":
            if self.bits is not None:
                raise InvlightError(
                    f"noise spec {str(self)!r}: bits:{self.bits} applies to PNG and TIFF; "
                    "EXR images are 32-bit float"
                )
            return dataclasses.replace(self, clip=bool(self.clip))
        if self.clip is False:
            raise InvlightError(
                f"noise spec {str(self)!r}: hdr needs EXR images; {format.upper()} files "
                "hold values in [0, 1] only"
            )
        bits = self.bits or (8 if format == "png" else 16)
        return dataclasses.replace(self, bits=bits, clip=True)

    def __str__(self) -> str:
        terms = []
        if self.photons is not None:
            terms.append(f"poisson:{self.photons:g}")
        if self.gaussian > 0.0:
            terms.append(f"gaussian:{self.gaussian:g}")
        if self.exposure != 1.0:
            terms.append(f"exposure:{self.exposure:g}")
        if self.bits is not None:
            terms.append(f"bits:{self.bits}")
        if self.clip is not None:
            terms.append("ldr" if self.clip else "hdr")
        if self.encoding != "linear":
            terms.append(self.encoding)
        return ",".join(terms) or "none"


# Each term's key -> what it sets (a term may be given once); and the keys that take values.
_KINDS = {
    "none": "none",
    "gaussian": "gaussian",
    "poisson": "poisson",
    "exposure": "exposure",
    "bits": "bits",
    "ldr": "clip",
    "hdr": "clip",
    "linear": "encoding",
    "srgb": "encoding",
}
_VALUED = ("gaussian", "poisson", "exposure", "bits")


def _bad(text: str, why: str):
    return InvlightError(f"bad noise spec {text!r}: {why}; expected {GRAMMAR}")


def _number(text: str, term: str, value: str, positive: bool) -> float:
    try:
        x = float(value)
    except ValueError:
        x = math.nan
    ok = math.isfinite(x) and (x > 0.0 if positive else x >= 0.0)
    if not ok:
        raise _bad(
            text,
            f"{term} needs a {'positive' if positive else 'non-negative'} "
            f"finite number, got {value!r}",
        )
    return x


def parse_noise(text) -> NoiseSpec:
    """Parse a noise spec (see the module docstring); a NoiseSpec passes through."""
    if isinstance(text, NoiseSpec):
        return text
    if not isinstance(text, str):
        raise InvlightError(f"bad noise spec {text!r}: expected a string, {GRAMMAR}")
    terms = [t.strip() for t in text.strip().lower().split(",")]
    if terms == [""]:
        raise _bad(text, "it is empty")
    values: dict = {}
    seen: set[str] = set()
    for term in terms:
        key, sep, value = term.partition(":")
        if key not in _KINDS:
            raise _bad(text, f"unknown term {term!r}")
        kind = _KINDS[key]
        if kind in seen:
            raise _bad(text, f"{kind} is given twice")
        seen.add(kind)
        if key in _VALUED and not sep:
            raise _bad(text, f"{key} needs a value ({key}:VALUE)")
        if key not in _VALUED and sep:
            raise _bad(text, f"{key!r} takes no value")
        if key == "gaussian":
            values["gaussian"] = _number(text, key, value, positive=False)
        elif key == "poisson":
            values["photons"] = _number(text, key, value, positive=True)
        elif key == "exposure":
            values["exposure"] = _number(text, key, value, positive=True)
        elif key == "bits":
            if value not in ("8", "16"):
                raise _bad(text, f"bits must be 8 or 16, got {value!r}")
            values["bits"] = int(value)
        elif kind == "clip":
            values["clip"] = key == "ldr"
        elif kind == "encoding":
            values["encoding"] = key
    if "none" in seen and ({"gaussian", "poisson"} & seen):
        raise _bad(text, "'none' cannot be combined with gaussian or poisson")
    return NoiseSpec(**values)


def expose(scene, exposure: float):
    """The scene a camera at `exposure` sees: emission, global ambient and every light's
    ambient, diffuse and specular colours scaled (everything the equation is linear in)."""
    if exposure == 1.0:
        return scene
    e = float(exposure)
    material = eqx.tree_at(lambda m: m.emission, scene.material, e * scene.material.emission)
    model = eqx.tree_at(lambda m: m.ambient, scene.light_model, e * scene.light_model.ambient)
    lights = tuple(
        eqx.tree_at(
            lambda li: (li.ambient, li.diffuse, li.specular),
            light,
            (e * light.ambient, e * light.diffuse, e * light.specular),
        )
        for light in scene.lights
    )
    return scene.replace(material=material, light_model=model, lights=lights)


def apply_noise(image, spec: NoiseSpec, rng: np.random.Generator) -> np.ndarray:
    """Shot noise then read noise on a linear image, as float64 (clipping is `clip`).

    Shot noise needs non-negative values: a negative value (there are none in a render)
    collects no photons.
    """
    image = np.asarray(image, dtype=np.float64)
    if spec.photons is not None:
        counts = rng.poisson(np.maximum(image, 0.0) * spec.photons)
        image = counts / spec.photons
    if spec.gaussian > 0.0:
        image = image + rng.normal(0.0, spec.gaussian, image.shape)
    return image


def clip(image, spec: NoiseSpec) -> np.ndarray:
    """Clip to [0, 1] when the (resolved) spec is LDR."""
    return np.clip(image, 0.0, 1.0) if spec.clip else np.asarray(image)
