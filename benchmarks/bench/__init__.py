"""`invlight bench`: time against accuracy for every knob of a fit, against peers.

    invlight bench [--quick] --out DIR      (from a checkout; or: cd benchmarks && python -m bench)

writes DIR/results.json ({"machine", "reference", "headline", "rows", "scaling"}),
DIR/results.md (tables and the headline ratios) and DIR/tradeoff.png, rewritten after
every row, so that an interrupted run leaves valid output.

The reference scene is data_synth's "spot_sphere" (a spotlight over a sphere on a ground
plane), 8 views at 256x256 (--quick: 8 views at 128x128), in two free sets: "all" (the
preset's own list, 15 scalars; only invlight fits the cutoff, a step in the images) and
"no-cutoff" (the cutoff held at its true value, 14 scalars), on which every method is
compared: the same residual (`fitters.Residuals`), start and coordinates.  Whole-process
rows time `invlight fit` against benchmarks/scipy_fit.py as fresh processes.

The package uses only invlight's, fitters' and data_synth's public APIs:

- `cases`: problem set-up (synthetic sets, free sets, the truth, the residual);
- `peers`: scipy's least_squares (2-point, JAX Jacobian) and optax Adam;
- `runs`: timing, memory (psutil), BLAS threads (threadpoolctl), one row per run;
- `process`: the whole-process rows; `scaling`: the scaling study (full mode);
- `plan`: what a run does; `session`: a run; `report`: results.json, results.md and tradeoff.png.
"""

from .session import main, run

__all__ = ["main", "run"]
