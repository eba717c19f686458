"""The benchmark's machinery on a tiny problem (one 32x32 view): rows, table and plot."""

import json
import math

from fitters import bench

REQUIRED = (
    "method", "peer", "dtype", "knobs", "seconds", "compile_seconds", "steps", "param_error",
    "rmse", "peak_rss_mb", "step_cost_in_forward_evals", "free", "status",
)  # fmt: skip


def test_tiny_bench_writes_rows_table_and_plot(tmp_path):
    bench.run(tmp_path, "tiny")
    record = json.loads((tmp_path / "results.json").read_text())
    rows = record["rows"]
    assert {r["method"] for r in rows} == {"invlight-bfgs", "scipy-trf-2point", "optax-adam"}
    for r in rows:
        assert r["status"] != "error", r["error"]
        missing = [k for k in REQUIRED if k not in r]
        assert not missing, (r["method"], missing)
        assert r["peer"] == (r["method"] != "invlight-bfgs")
        assert math.isfinite(r["seconds"]) and r["seconds"] > 0
        assert math.isfinite(r["param_error"]) and r["param_error"] >= 0
        assert r["compile_seconds"] >= 0 and r["steps"] > 0
    # The least-squares methods solve this noise-free problem; the headline sees them.
    assert all(r["param_error"] < 1e-4 for r in rows if r["method"] != "optax-adam")
    h = record["headline"]
    assert h["scipy_2point_over_invlight"] > 0
    assert h["invlight_fastest"]["method"] == "invlight-bfgs"
    assert record["machine"]["cpu_count"] >= 1 and "load_average" in record["machine"]
    md = (tmp_path / "results.md").read_text()
    assert "scipy trf 2-point fastest to 1e-4 / invlight fastest to 1e-4 =" in md
    assert md.count("| invlight-bfgs |") == 1
    png = (tmp_path / "tradeoff.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000


def test_pareto_front():
    rows = [
        dict(param_error=1e-2, seconds=1.0),
        dict(param_error=1e-6, seconds=3.0),
        dict(param_error=1e-4, seconds=2.0),
        dict(param_error=1e-3, seconds=5.0),  # beaten by the 1e-4 row in both
    ]
    front = bench._pareto(rows)
    assert [r["seconds"] for r in front] == [3.0, 2.0, 1.0]
