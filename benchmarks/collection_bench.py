"""A collection of image sets: 24 separate `invlight fit` processes against one
`invlight fit` over all 24 (issue #13).

    python benchmarks/collection_bench.py [--sets 24] [--jobs N] [--work DIR]

Each set: `vertex_gl`, 4 views at 160x160, vertex shading, 10 free scalars (material
diffuse, specular, shininess and the point light's attenuation; material ambient at its
true value), gaussian noise 0.002, a different starting guess and noise per seed.  Prints
a table (total and per-set seconds, the ratio, the largest difference between the two
runs' fitted values) and writes it to benchmarks/results/collection.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import data_synth

FREE = ["material.diffuse", "material.specular", "material.shininess", "lights.0.attenuation"]
HERE = Path(__file__).resolve().parent


def make_sets(root: Path, n: int) -> list[Path]:
    paths = []
    for i in range(n):
        s = data_synth.make("vertex_gl", seed=i, views=4, size=(160, 160), noise="gaussian:0.002")
        path = s.write(root / f"set{i:02d}")
        data, truth = (
            json.loads(path.read_text()),
            json.loads((path.parent / "truth.json").read_text()),
        )
        data["material"]["ambient"] = truth["material"]["ambient"]  # not fitted: its truth
        data["free"] = FREE
        path.write_text(json.dumps(data, indent=1))
        paths.append(path)
    return paths


def _invlight(*args) -> None:
    cmd = [sys.executable, "-m", "invlight.cli", "fit", *map(str, args), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr}")


def _values(fit_json: Path) -> dict[str, float]:
    return {p["name"]: p["value"] for p in json.loads(fit_json.read_text())["parameters"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", type=int, default=24)
    ap.add_argument("--jobs", type=int)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "collection.md")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="collection-bench-"))
    sets = make_sets(work / "sets", a.sets)
    separate, together = work / "separate", work / "together"
    shutil.rmtree(separate, ignore_errors=True)
    shutil.rmtree(together, ignore_errors=True)
    load = os.getloadavg()[0]

    t0 = time.perf_counter()
    for path in sets:
        _invlight(path, "--out", separate / f"{path.parent.name}.json")
    t_separate = time.perf_counter() - t0

    t0 = time.perf_counter()
    _invlight(*sets, "--out", together, *(["--jobs", a.jobs] if a.jobs else []))
    t_together = time.perf_counter() - t0

    diff = 0.0
    for path in sets:
        x = _values(separate / f"{path.parent.name}.json")
        y = _values(together / path.parent.name / "fit.json")
        assert x.keys() == y.keys()
        diff = max(diff, max(abs(x[k] - y[k]) / max(abs(x[k]), 1e-12) for k in x))
    summary = json.loads((together / "summary.json").read_text())
    statuses = sorted({r["status"] for r in summary["sets"]})
    n, ratio = len(sets), t_separate / t_together
    lines = [
        f"# {n} image sets (vertex_gl, 4 views at 160x160, vertex shading, 10 free scalars)",
        "",
        f"{os.cpu_count()} cores, load average {load:.1f} at the start; statuses {statuses}.",
        "",
        "| run | seconds | per set |",
        "|---|---|---|",
        f"| (a) {n} separate `invlight fit` processes | {t_separate:.1f} | {t_separate / n:.2f} |",
        f"| (b) one `invlight fit` over all {n} | {t_together:.1f} | {t_together / n:.2f} |",
        "",
        f"**(a) / (b) = {ratio:.1f}x** (goal: 6x).  Largest relative difference between the",
        f"two runs' fitted values: {diff:.1e}.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)


if __name__ == "__main__":
    main()
