"""data_synth: synthetic image sets with known truth, rendered by invlight's own renderer.

`make(preset, ...)` renders a named preset (`PRESETS`), adds a camera's noise
(`parse_noise`) and returns a `SyntheticSet`, whose `write(folder)` writes scene.json, the
mesh, the images and truth.json (docs/scene-format.md).
"""

from ._make import FORMATS, SyntheticSet, make, perturb
from ._noise import GRAMMAR, NoiseSpec, parse_noise
from ._presets import PRESETS, Preset, describe_presets

__all__ = [
    "FORMATS",
    "GRAMMAR",
    "PRESETS",
    "NoiseSpec",
    "Preset",
    "SyntheticSet",
    "describe_presets",
    "make",
    "parse_noise",
    "perturb",
]
