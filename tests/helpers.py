"""Test helpers: an independent float64 NumPy transcription of the GL lighting equation,
and finite-difference checks.  Written from the GL 2.1 spec, section 2.14.1, point by
point and light by light, sharing no code with invlight."""

import math

import numpy as np

from invlight import Light, LightModel, Material


def _unit(v):
    n = math.sqrt(float(np.dot(v, v)))
    return v / n if n > 0 else v * 0.0


def reference_shade(positions, normals, material, lights, light_model, orthographic=False):
    m = {k: np.asarray(getattr(material, k), float) for k in
         ("emission", "ambient", "diffuse", "specular", "shininess")}
    out = []
    for P, n in zip(np.asarray(positions, float), np.asarray(normals, float)):
        c = m["emission"] + m["ambient"] * np.asarray(light_model.ambient, float)
        E = _unit(-P) if light_model.local_viewer else np.array([0.0, 0.0, 1.0])
        for L in lights:
            pos = np.asarray(L.position, float)
            if pos[3] == 0:
                VP, att = _unit(pos[:3]), 1.0
            else:
                v = pos[:3] / pos[3] - P
                d = math.sqrt(float(np.dot(v, v)))
                VP = _unit(v)
                k0, k1, k2 = np.asarray(L.attenuation, float)
                att = 1.0 / (k0 + k1 * d + k2 * d * d)
                if light_model.orthographic_unattenuated and orthographic:
                    att = 1.0
            cutoff = float(L.spot_cutoff)
            spot = 1.0
            if cutoff != 180.0:
                cos_a = float(np.dot(-VP, _unit(np.asarray(L.spot_direction, float))))
                if cos_a >= math.cos(math.radians(cutoff)):
                    spot = max(cos_a, 0.0) ** float(L.spot_exponent)
                else:
                    spot = 0.0
            ndl = float(np.dot(n, VP))
            h = _unit(VP + E)
            ndh = max(float(np.dot(n, h)), 0.0)
            f = 1.0 if ndl > 0 else 0.0
            term = (m["ambient"] * np.asarray(L.ambient, float)
                    + max(ndl, 0.0) * m["diffuse"] * np.asarray(L.diffuse, float)
                    + f * ndh ** float(m["shininess"]) * m["specular"]
                    * np.asarray(L.specular, float))
            c = c + att * spot * term
        if light_model.clamp:
            c = np.clip(c, 0.0, 1.0)
        out.append(c)
    return np.array(out)


def central_difference(f, x, h=1e-6):
    """Jacobian of f at x by central differences, shape f(x).shape + x.shape."""
    x = np.asarray(x, float)
    f0 = np.asarray(f(x))
    J = np.zeros(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        J[(...,) + idx] = (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h)
    return J


def random_scene(rng, n_lights, local_viewer, clamp=True):
    """A random material, `n_lights` lights of every kind and a light model."""

    def colour():
        return rng.uniform(0, 1, 3)

    material = Material(emission=colour() * 0.2, ambient=colour(), diffuse=colour(),
                        specular=colour(), shininess=rng.uniform(0, 128))
    lights = []
    for _ in range(n_lights):
        w = float(rng.integers(2))  # directional or positional
        spot = rng.integers(2) == 1
        lights.append(Light(
            position=np.append(rng.normal(size=3) * 2, w), ambient=colour() * 0.3,
            diffuse=colour(), specular=colour(), spot_direction=rng.normal(size=3),
            spot_exponent=rng.uniform(0, 128) if spot else 0.0,
            spot_cutoff=rng.uniform(5, 90) if spot else 180.0,
            attenuation=rng.uniform(0, 1, 3) + np.array([0.1, 0, 0])))
    model = LightModel(ambient=colour() * 0.5, local_viewer=local_viewer, clamp=clamp)
    return material, lights, model


def random_points(rng, n, centre=(0.0, 0.0, -2.0), half_width=1.0):
    """n points in a box and random unit normals."""
    P = rng.uniform(-half_width, half_width, (n, 3)) + np.asarray(centre)
    normals = rng.normal(size=(n, 3))
    return P, normals / np.linalg.norm(normals, axis=1, keepdims=True)
