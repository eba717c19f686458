"""Problem set-up: synthetic sets, the free list of each case, the truth, and the one
residual (`fitters.Residuals` on `fitters.make_problem`) that every method is measured on."""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import data_synth
import fitters
import invlight

TARGET = 1e-4  # the parameter error the headline compares at
REFERENCE = dict(views=8, size=256)
QUICK = dict(views=8, size=128)
TINY = dict(views=1, size=32)
NOISE = "gaussian:0.01"
CUTOFF = "lights.0.spot_cutoff"  # held in the "no-cutoff" free set: a step in the images


@dataclasses.dataclass(eq=False)
class Case:
    """One fitting problem: images, a start scene (one object for every fit of the case:
    fitters compile per scene object) and the truth of its free parameters."""

    label: str
    synth: data_synth.SyntheticSet
    scene: invlight.Scene  # the start, every group that is not free at its true value
    free_label: str
    gbufs: list
    params: list[fitters.Parameter]
    truth: np.ndarray
    noise: str
    mode: str
    lights: int

    @property
    def images(self):
        return self.synth.images

    @property
    def free(self) -> list[str]:
        return list(self.scene.free)

    @property
    def pixels(self) -> int:
        return int(sum(len(g.pixel) for g in self.gbufs))

    @property
    def describe(self) -> dict:
        v = self.scene.views[0]
        return dict(
            free=self.free_label,
            n_free=len(self.params),
            noise=self.noise,
            mode=self.mode,
            lights=self.lights,
            views=len(self.scene.views),
            width=v.width,
            height=v.height,
            pixels=self.pixels,
        )

    def param_error(self, values) -> tuple[float, str]:
        """The largest relative error over the free parameters, and whose."""
        return param_error(self.truth, [p.name for p in self.params], values)


def param_error(truth, names, values) -> tuple[float, str]:
    truth = np.asarray(truth, np.float64)
    scale = np.where(truth != 0, np.abs(truth), 1.0)
    err = np.abs(np.asarray(values, np.float64) - truth) / scale
    if not np.all(np.isfinite(err)):
        return math.inf, "non-finite"
    k = int(np.argmax(err))
    return float(err[k]), names[k]


def held_at_truth(start, truth, groups):
    """`start` with its free groups other than `groups` set to their values in `truth`,
    and `groups` as its free list."""
    held = [g for g in start.free if g not in groups]
    if held:
        params = fitters.free_parameters(truth, held)
        start = fitters.with_values(start, params, [p.get(truth) for p in params])
    return start.replace(free=tuple(groups))


def no_cutoff(groups) -> list[str]:
    return [g for g in groups if g != CUTOFF]


def lights_preset(n: int) -> data_synth.Preset:
    """spot_sphere with `n` copies of its spotlight turned about the vertical axis (each
    1/n as bright); free: the material's ambient, diffuse, specular and shininess."""
    base = data_synth.PRESETS["spot_sphere"]

    def build(views, width, height):
        scene = base.build(views, width, height)
        light = scene.lights[0]
        lights = []
        for i in range(n):
            a = 2 * math.pi * i / n
            R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
            p = np.asarray(light.position, np.float64)
            moved = eqx.tree_at(
                lambda r: (r.position, r.spot_direction, r.diffuse, r.specular, r.ambient),
                light,
                (
                    np.r_[R @ p[:3], p[3]],
                    R @ np.asarray(light.spot_direction, np.float64),
                    np.asarray(light.diffuse) / n,
                    np.asarray(light.specular) / n,
                    np.asarray(light.ambient) / n,
                ),
            )
            lights.append(moved)
        free = ("material.ambient", "material.diffuse", "material.specular", "material.shininess")
        return scene.replace(lights=tuple(lights), free=free)

    return data_synth.Preset(
        f"spot_sphere_x{n}", base.purpose, base.gauge, build, base.views, base.size
    )


class Cases:
    """Builds and caches synthetic sets and the cases made of them."""

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._sets: dict = {}
        self._cases: dict = {}

    def synth(self, views, size, noise="none", shading="fragment", lights=1):
        key = (views, size, noise, shading, lights)
        if key not in self._sets:
            preset = "spot_sphere" if lights == 1 else lights_preset(lights)
            s = data_synth.make(
                preset, views=views, size=(size, size), seed=self.seed, noise=noise,
                shading=shading,
            )  # fmt: skip
            self._sets[key] = (s, invlight.gbuffers(s.scene))
        return self._sets[key]

    def get(
        self, views, size, *, free="all", noise="none", mode="fragment", lights=1, groups=None
    ) -> Case:
        """`free`: "all" (the preset's own list), "no-cutoff", or a label for `groups`."""
        key = (views, size, free, noise, mode, lights, tuple(groups or ()))
        if key not in self._cases:
            s, gbufs = self.synth(views, size, noise, mode, lights)
            if groups is None:
                groups = no_cutoff(s.scene.free) if free == "no-cutoff" else list(s.scene.free)
            scene = held_at_truth(s.scene, s.truth, groups)
            params = fitters.free_parameters(scene)
            truth = np.array([p.get(s.truth) for p in params])
            self._cases[key] = Case(
                f"{views}x{size}", s, scene, free, gbufs, params, truth, noise, mode, lights
            )
        return self._cases[key]


@functools.lru_cache(maxsize=64)
def problem(case: Case, dtype: str = "float64", subsample: float = 1.0):
    """(fitters.Residuals, fitters.Problem) of the case: the residual every method uses."""
    p = fitters.make_problem(
        case.scene, case.images, case.gbufs, dtype=jnp.dtype(dtype), subsample=subsample
    )
    return fitters.Residuals(case.scene, tuple(case.params)), p
