"""What a fit returns: `FitResult`, its `Status` and `Stats`, and FIT.json (`to_json`)."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from pathlib import Path

import numpy as np

from invlight import Scene, scene_to_dict, write_atomically

__all__ = ["FitResult", "Progress", "Stats", "Status", "finite_json", "write_json"]

FORMAT = "invlight.fit/1"


class Status(enum.Enum):
    """Why the fit stopped; FIT.json's `stats.status` is the member's name."""

    converged = "converged"
    max_steps = "stopped at the step limit (max_steps) before converging"
    failed = "the solver failed (a step it could not take)"
    interrupted = "interrupted (Ctrl-C); the values are the best point reached"

    @property
    def message(self) -> str:
        return self.value


@dataclasses.dataclass(frozen=True)
class Progress:
    """What `fit(..., callback=)` receives after each solver step."""

    stage: str  # e.g. "", "0.0625 of the pixels", "edge 1 deg", "exact edge"
    step: int  # steps taken so far, over all stages
    cost: float  # half the sum of squared residuals after the step
    step_size: float  # the largest change of a (scaled) parameter in the step
    elapsed: float  # seconds since the fit began


@dataclasses.dataclass
class Stats:
    """FIT.json's `stats`: how the fit went and how well it fits."""

    status: Status
    solver: str  # one of SOLVERS
    dtype: str  # the solve's working precision (the analysis is float64)
    steps: int  # solver steps over all stages
    seconds: float  # the whole fit, from loading to the result
    rmse: float  # root mean square residual over every covered pixel channel
    chi2: float  # the sum of squared residuals
    reduced_chi2: float  # chi2 / (n_residuals - n_free): the noise variance it implies
    n_residuals: int
    n_free: int  # the free scalars the images determine (the others are held)
    aic: float  # Akaike and Bayesian information criteria (`information_criteria`)
    bic: float
    loss: str
    subsample: float | list[float]  # the fraction of pixels, or the coarse-to-fine schedule
    solve_seconds: float  # in the solver's steps
    step_seconds: float | None  # the median step
    mode: str  # "vertex" or "fragment" shading
    free: list[str]  # the free groups
    # Goodness of fit (`fitters/_quality.py`): per view rmse, pixels, residual percentiles
    # and noise; and the verdict, {"verdict": "good" | "poor", "reason", "noise_floor", ...}.
    views: list[dict] = dataclasses.field(default_factory=list)
    fit_quality: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["status"] = self.status.name
        return d


@dataclasses.dataclass
class FitResult:
    scene: Scene  # the fitted scene
    parameters: list[dict]  # one per free scalar: name, value, start, stderr, identifiable, held
    stats: Stats
    warnings: list[str]
    correlation: np.ndarray | None = None
    history: list[float] = dataclasses.field(default_factory=list)  # cost after each step

    @property
    def status(self) -> Status:
        return self.stats.status

    @property
    def converged(self) -> bool:
        return self.stats.status is Status.converged

    def value(self, name: str) -> float:
        return next(p["value"] for p in self.parameters if p["name"] == name)

    def to_json(self) -> dict:
        """FIT.json as a dict: the fitted records, one row per free scalar, statistics."""
        d = scene_to_dict(self.scene)
        out = {"format": FORMAT}
        out.update({k: d[k] for k in ("material", "lights", "light_model")})
        out["parameters"] = self.parameters
        out["correlation"] = (
            None if self.correlation is None else np.round(self.correlation, 6).tolist()
        )
        out["stats"] = self.stats.to_json()
        out["warnings"] = self.warnings
        return finite_json(out)


def finite_json(x):
    """`x` as JSON-ready data: NumPy numbers become Python ones, tuples lists, and
    non-finite floats null, so FIT.json and the benchmark's results never hold NaN."""
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return finite_json(x.tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


def write_json(path, data) -> None:
    """Write JSON atomically: a complete file or none."""
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    write_atomically(Path(path), lambda tmp: tmp.write_text(text))
