"""A collection of image sets: 24 separate `invlight fit` processes against one
`invlight fit` over all 24 (issue #13).

    python benchmarks/collection_bench.py [--sets 24] [--jobs N] [--work DIR]

Each set: `vertex_gl`, 4 views at 160x160, vertex shading, 10 free scalars (material
diffuse, specular, shininess and the point light's attenuation; material ambient at its
true value), gaussian noise 0.002, a different starting guess and noise per seed.

Both runs use JAX's persistent compilation cache as a user's would, each in a folder of its
own that starts empty: (a) keeps it from one process to the next (a shell loop), (b) is one
`invlight fit` over the 24 on the default local workers (one per core), then the same run
again with (b)'s cache kept.  Prints a table (total and per-set seconds, the ratio, the
largest difference between (a)'s and (b)'s fitted values) and writes it to
benchmarks/results/collection.md.  Whole-process wall times, from a shell's point of view.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import data_synth

FREE = ["material.diffuse", "material.specular", "material.shininess", "lights.0.attenuation"]
HERE = Path(__file__).resolve().parent


def make_sets(root: Path, n: int) -> list[Path]:
    shutil.rmtree(root, ignore_errors=True)  # a --work of an earlier run: made anew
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


def _invlight(*args, cache: Path) -> float:
    """One `invlight fit` process with its compilation cache in `cache`; its seconds."""
    cmd = [sys.executable, "-m", "invlight.cli", "fit", *map(str, args), "--quiet"]
    env = {**os.environ, "INVLIGHT_CACHE_DIR": str(cache)}
    env.pop("INVLIGHT_NO_CACHE", None)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    if r.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr}")
    return seconds


def _values(fit_json: Path) -> dict[str, float]:
    return {p["name"]: p["value"] for p in json.loads(fit_json.read_text())["parameters"]}


def _max_difference(sets, separate: Path, together: Path) -> float:
    """The largest relative difference between (a)'s and (b)'s fitted values."""
    diff = 0.0
    for path in sets:
        x = _values(separate / f"{path.parent.name}.json")
        y = _values(together / path.parent.name / "fit.json")
        assert x.keys() == y.keys()
        diff = max(diff, max(abs(x[k] - y[k]) / max(abs(x[k]), 1e-12) for k in x))
    return diff


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", type=int, default=24)
    ap.add_argument("--jobs", type=int)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "collection.md")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="collection-bench-"))
    sets = make_sets(work / "sets", a.sets)
    for folder in ("separate", "together", "again", "cache-a", "cache-b"):
        shutil.rmtree(work / folder, ignore_errors=True)
    separate, together, again = work / "separate", work / "together", work / "again"
    loads = [os.getloadavg()[0]]

    # (a) as a shell loop would: one process per set, the compilation cache starting empty
    # and kept from one process to the next.
    per_process = [
        _invlight(path, "--out", separate / f"{path.parent.name}.json", cache=work / "cache-a")
        for path in sets
    ]
    t_separate = sum(per_process)
    loads.append(os.getloadavg()[0])

    # (b) one collection run with a cache of its own, starting empty; then the same run
    # again (its cache now holds (b)'s compiled code).
    jobs = ["--jobs", a.jobs] if a.jobs else []
    t_together = _invlight(*sets, "--out", together, *jobs, cache=work / "cache-b")
    loads.append(os.getloadavg()[0])
    t_again = _invlight(*sets, "--out", again, *jobs, cache=work / "cache-b")
    loads.append(os.getloadavg()[0])

    diff = max(_max_difference(sets, separate, d) for d in (together, again))
    summary = json.loads((together / "summary.json").read_text())
    statuses = sorted({r["status"] for r in summary["sets"]})
    worker = sorted(r["seconds"] for r in summary["sets"])
    n, ratio = len(sets), t_separate / t_together
    lines = [
        f"# {n} image sets (vertex_gl, 4 views at 160x160, vertex shading, 10 free scalars)",
        "",
        f"{os.cpu_count()} cores; load average (1 min) {', '.join(f'{x:.1f}' for x in loads)}",
        f"before (a), (b), the repeat and after; statuses {statuses}; (b) on "
        f"{'--jobs ' + str(a.jobs) if a.jobs else 'the default workers (one per core)'}.",
        "",
        "| run | seconds | per set |",
        "|---|---|---|",
        f"| (a) {n} separate `invlight fit` processes (cache empty at the first) "
        f"| {t_separate:.1f} | {t_separate / n:.2f} (median process "
        f"{statistics.median(per_process):.2f}, first {per_process[0]:.2f}) |",
        f"| (b) one `invlight fit` over all {n} (cache empty) | {t_together:.1f} "
        f"| {t_together / n:.2f} (median in a worker {statistics.median(worker):.2f}, "
        f"slowest {worker[-1]:.2f}) |",
        f"| (b) again (its cache kept) | {t_again:.1f} | {t_again / n:.2f} |",
        "",
        f"**(a) / (b) = {ratio:.1f}x** (goal: 6x; against the repeat "
        f"{t_separate / t_again:.1f}x).  Largest relative difference between (a)'s and",
        f"(b)'s fitted values: {diff:.1e}.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)


if __name__ == "__main__":
    main()
