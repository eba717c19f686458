"""The benchmark's machinery on a tiny problem (one 32x32 view): rows, table and plot; and
what the quick plan covers."""

import json
import math
import time

import jax

from fitters import bench

REQUIRED = (
    "method", "peer", "dtype", "knobs", "seconds", "compile_seconds", "steps", "param_error",
    "rmse", "peak_rss_mb", "step_cost_in_forward_evals", "free", "status",
)  # fmt: skip
INVLIGHT = {f"invlight-{s}" for s in bench.INVLIGHT_SOLVERS}
PEERS = {"scipy-trf-2point", "scipy-trf-jaxjac", "optax-adam"}


def test_tiny_bench_writes_rows_table_and_plot(tmp_path):
    # As `invlight bench` runs: JAX's default (standard) dtype promotion, not the tests'
    # strict one, under which optax's Adam (fitters' solver="adam") cannot take a step:
    # its bias correction raises a float to its int32 step count.
    with jax.numpy_dtype_promotion("standard"):
        bench.run(tmp_path, "tiny")
    record = json.loads((tmp_path / "results.json").read_text())
    assert set(record) >= {"machine", "reference", "headline", "rows"}
    assert "proposals" not in record
    rows = record["rows"]
    # Every solver, both dtypes, both scipy peers and Adam.
    assert {r["method"] for r in rows} == INVLIGHT | PEERS
    assert {r["dtype"] for r in rows if not r["peer"]} == {"float32", "float64"}
    for r in rows:
        assert r["status"] != "error", r["error"]
        missing = [k for k in REQUIRED if k not in r]
        assert not missing, (r["method"], missing)
        assert r["peer"] == (r["method"] in PEERS)
        assert math.isfinite(r["seconds"]) and r["seconds"] > 0
        assert math.isfinite(r["param_error"]) and r["param_error"] >= 0
        assert r["compile_seconds"] >= 0 and r["steps"] > 0
        if not r["peer"]:  # the fit's own timing, from result.stats
            assert 0 < r["step_seconds"] <= r["solve_seconds"] <= r["seconds"]
    # The least-squares methods solve this noise-free problem in float64; the headline sees
    # them, and every invlight row competes for its fastest.
    solved = [r for r in rows if r["dtype"] == "float64" and "adam" not in r["method"]]
    assert solved and all(r["param_error"] < 1e-4 for r in solved)
    coarse = [r for r in rows if r["subsample"] == [1 / 16, 1.0]]
    assert len(coarse) == 1 and coarse[0]["method"] == "invlight-lm"
    assert coarse[0]["knobs"]["subsample"] == [1 / 16, 1.0]
    h = record["headline"]
    assert h["scipy_2point_over_invlight"] > 0 and h["scipy_jaxjac_over_invlight"] > 0
    reached = [r for r in rows if not r["peer"] and r["param_error"] <= bench.TARGET]
    assert h["invlight_fastest"]["seconds"] == min(r["seconds"] for r in reached)
    assert record["machine"]["cpu_count"] >= 1 and "load_average" in record["machine"]
    md = (tmp_path / "results.md").read_text()
    assert "scipy trf 2-point fastest to 1e-4 / invlight fastest to 1e-4 =" in md
    assert "## Rows" in md and "| sweep | method |" in md
    for m in INVLIGHT | PEERS:
        assert f"| {m} |" in md, m
    assert "subsample=0.0625,1" in md
    assert "patches" not in md and "Proposals" not in md
    png = (tmp_path / "tradeoff.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000


def test_quick_plan_covers_every_solver_dtype_and_peer():
    """What a quick run always does (its non-optional jobs, which no deadline skips)."""
    plan, ref = bench._plan("quick", bench.Cases())
    assert ref == bench.QUICK
    always = [job.fn for job in plan if not job.optional]
    fits = [fn.keywords for fn in always if fn.func is bench.run_invlight]
    assert {kw["solver"] for kw in fits} == set(bench.INVLIGHT_SOLVERS)
    assert {kw["dtype"] for kw in fits} == {"float32", "float64"}
    assert any(kw.get("subsample") == bench.SCHEDULES[0] for kw in fits)
    jacs = {fn.keywords["jac"] for fn in always if fn.func is bench.run_scipy}
    assert jacs == {"2-point", "jax"}
    assert any(fn.func is bench._adam_sweep for fn in always)
    optional = [job.fn.keywords for job in plan if job.optional]
    assert all(s in [kw.get("subsample") for kw in fits + optional] for s in bench.SCHEDULES)


def test_headline_considers_every_invlight_row():
    def row(method, seconds, error, **kw):
        base = dict(
            method=method, peer=not method.startswith("invlight"), dtype="float64",
            sweep="solver", seconds=seconds, param_error=error, steps=5, rtol=None,
            subsample=1.0, noise="none", free="no-cutoff", mode="fragment", status="converged",
        )  # fmt: skip
        return base | kw

    rows = [
        row("invlight-lm", 1.0, 1e-8),
        row("invlight-lm", 0.3, 2e-5, dtype="float32", sweep="subsample", subsample=(1 / 16, 1)),
        row("invlight-lm", 0.1, 1e-3, sweep="quality"),  # misses the target
        row("scipy-trf-2point", 6.0, 1e-8),
        row("scipy-trf-jaxjac", 3.0, 1e-8),
    ]
    h = bench.headline(rows)
    assert h["invlight_fastest"]["seconds"] == 0.3
    assert h["invlight_default"]["seconds"] == 1.0
    assert math.isclose(h["scipy_2point_over_invlight"], 20.0)
    assert math.isclose(h["scipy_jaxjac_over_default"], 3.0)
    assert bench._knob_text(rows[1]) == "subsample=0.0625,1"


def test_measure_returns_the_median_run():
    """Timed runs after the warm-up; the result is the median-timed run's.  A warm-up that
    compiles nothing (plain Python here) is itself the first timed run."""
    sleeps = iter([0.3, 0.02, 0.15])
    calls = []

    def fn():
        calls.append(len(calls))
        time.sleep(next(sleeps))
        return calls[-1]

    out, timing = bench._measure(fn, repeats=3, budget_s=100.0)
    assert timing["repeats"] == 3 and timing["warm_up_timed"]
    assert out == 2 and math.isclose(timing["seconds"], timing["times"][2], rel_tol=1e-3)


def test_pareto_front():
    rows = [
        dict(param_error=1e-2, seconds=1.0),
        dict(param_error=1e-6, seconds=3.0),
        dict(param_error=1e-4, seconds=2.0),
        dict(param_error=1e-3, seconds=5.0),  # beaten by the 1e-4 row in both
    ]
    front = bench._pareto(rows)
    assert [r["seconds"] for r in front] == [3.0, 2.0, 1.0]
