"""The benchmark (benchmarks/bench, in the checkout) on tiny problems: rows, tables, plot,
what the quick plan covers, the whole-process rows, and `invlight bench` without a
checkout."""

import json
import math
import re
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import fitters
from invlight.cli import main as cli

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import bench  # noqa: E402
from bench import cases, plan, process, report, runs  # noqa: E402

REQUIRED = (
    "method", "peer", "default", "dtype", "knobs", "seconds", "compile_seconds", "steps",
    "param_error", "rmse", "peak_rss_mb", "step_cost_in_forward_evals", "free", "status",
)  # fmt: skip
INVLIGHT = {f"invlight-{s}" for s in plan.INVLIGHT_SOLVERS}
PEERS = {"scipy-trf-2point", "scipy-trf-jaxjac", "optax-adam"}


@pytest.fixture(scope="module")
def tiny():
    jax.config.update("jax_enable_x64", True)
    c = cases.Cases()
    return c.get(1, 32, free="no-cutoff"), c


def _check_row(r):
    assert r["status"] != "error", r["error"]
    missing = [k for k in REQUIRED if k not in r]
    assert not missing, (r["method"], missing)
    assert r["peer"] == (r["method"] in PEERS)
    assert math.isfinite(r["seconds"]) and r["seconds"] > 0
    assert math.isfinite(r["param_error"]) and r["param_error"] >= 0
    assert r["compile_seconds"] >= 0 and r["steps"] > 0 and r["peak_rss_mb"] > 0
    assert r["step_cost_in_forward_evals"] > 0
    if not r["peer"]:  # the fit's own timing, from result.stats
        assert 0 < r["step_seconds"] <= r["solve_seconds"] <= r["seconds"]


@pytest.mark.slow  # (~26 s of the default run)
def test_rows_on_the_same_residual_and_the_outputs(tiny, tmp_path):
    """The default fit and the peers on one 32x32 view; results.json, .md and .png."""
    case, _ = tiny
    assert "lights.0.spot_cutoff" not in case.free and len(case.params) == 14
    assert case.scene.lights[0].spot_cutoff == case.synth.truth.lights[0].spot_cutoff
    rows = [
        runs.run_invlight(case, repeats=1, budget_s=0.0),
        runs.run_invlight(
            case,
            dtype="float32",
            subsample=(1 / 16, 1.0),
            sweep="subsample",
            repeats=1,
            budget_s=0.0,
        ),  # fmt: skip
        runs.run_scipy(case, jac="jax", repeats=1, budget_s=0.0),
        runs.run_adam(case, rate=0.03, steps=20, repeats=1, budget_s=0.0),
    ]
    for r in rows:
        _check_row(r)
    assert [r["default"] for r in rows] == [True, False, None, None]
    assert rows[0]["param_error"] < 1e-4 and rows[2]["param_error"] < 1e-4
    assert rows[1]["knobs"]["subsample"] == (1 / 16, 1.0)
    record = dict(quick=True, machine=runs.machine(), rows=rows, scaling=[],
                  reference=dict(description="tiny"))  # fmt: skip
    report.write_outputs(tmp_path, record)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved) >= {"machine", "reference", "headline", "rows"}
    assert saved["headline"]["scipy_jaxjac_over_default"] > 0
    assert saved["headline"]["default_step_cost_in_forward_evals_fragment"] > 0
    md = (tmp_path / "results.md").read_text()
    assert "## Rows" in md and "| sweep | method |" in md and "subsample=0.0625,1" in md
    for m in ("invlight-lm", "scipy-trf-jaxjac", "optax-adam"):
        assert f"| {m} |" in md, m
    png = (tmp_path / "tradeoff.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000


@pytest.mark.slow
def test_tiny_plan_writes_every_kind_of_row(tmp_path):
    with jax.numpy_dtype_promotion("standard"):  # as `invlight bench` runs
        bench.run(tmp_path, "tiny")
    record = json.loads((tmp_path / "results.json").read_text())
    rows = record["rows"]
    assert {r["method"] for r in rows} == INVLIGHT | PEERS
    assert {r["mode"] for r in rows if r["default"]} == {"fragment", "vertex"}
    for r in rows:
        _check_row(r)
    solved = [r for r in rows if r["dtype"] == "float64" and "adam" not in r["method"]]
    assert solved and all(r["param_error"] < 1e-4 for r in solved)
    h = record["headline"]
    reached = [r for r in rows if report._comparable(r) and not r["peer"]]
    assert h["invlight_fastest"]["seconds"] == min(r["seconds"] for r in reached)
    assert h["default_step_cost_in_forward_evals_vertex"] > 0


@pytest.mark.slow
def test_whole_process_rows(tmp_path, tiny):
    """`invlight fit` and benchmarks/scipy_fit.py as fresh processes, first and repeat."""
    rows = []
    process.process_rows(tmp_path, 1, 32, lambda r, where="rows": rows.append(r))
    assert [(r["method"], r["run"]) for r in rows] == [
        (m, run) for run in process.RUNS for m in ("invlight-fit", "scipy-script")
    ]
    for r in rows:
        assert r["status"] == "converged", r
        assert r["param_error"] < 1e-4 and r["mode"] == "vertex" and r["seconds"] > 0
        assert r["seconds_per_step"] > 0
        # The median of its interleaved runs, each its own process.
        assert r["repeats"] == len(r["seconds_all"]) == process.RUNS_EACH
        assert r["seconds"] == pytest.approx(np.median(r["seconds_all"]), abs=1e-3)
    assert rows[0]["step_cost_in_forward_evals"] > 0  # invlight's median step
    assert [r["default"] for r in rows] == [True, False, True, False]
    assert rows[1]["agreement"] < 1e-4
    assert any((tmp_path / "cache-invlight-fit-0").iterdir())  # the repeats' cache
    assert any((tmp_path / f"cache-invlight-fit-{process.RUNS_EACH - 1}").iterdir())
    h = report.headline(rows)
    assert h["process_repeat"]["scipy_over_invlight"] > 0


def test_interleaved_rows_time_the_headline_in_alternation(tiny):
    """scipy 2-point, the default fit and `--quality fast`, round after round: each row's
    seconds the median of its rounds, the invlight rows' ratios scipy's time over theirs
    in the same round; the headline reports the median ratio."""
    case, _ = tiny
    rows = []
    runs.interleaved(case, 3, lambda r: rows.append(r))
    assert [(r["method"], r["quality"], r["peer"]) for r in rows] == [
        ("scipy-trf-2point", None, True), ("invlight-lm", None, False),
        ("invlight-lm", "fast", False),
    ]  # fmt: skip
    assert [r["default"] for r in rows] == [False, True, False]
    peer = rows[0]["times"]
    for r in rows:
        assert r["sweep"] == "interleaved" and r["repeats"] == len(r["times"]) == 3
        assert r["status"] == "converged"
        assert r["seconds"] == pytest.approx(np.median(r["times"]), abs=1e-3)
    for r in rows[1:]:
        assert r["ratios"] == pytest.approx([p / t for p, t in zip(peer, r["times"])])
    assert rows[0]["param_error"] < 1e-4 and rows[1]["param_error"] < 1e-4
    assert not any(report._comparable(r) for r in rows)  # (not in the per-row headline)
    h = report.headline(rows)
    for name, r in (("default", rows[1]), ("fast", rows[2])):
        got = h[f"interleaved_{name}"]
        assert got["scipy_2point_over_invlight"] == pytest.approx(np.median(r["ratios"]))
        assert got["lowest"] <= got["scipy_2point_over_invlight"] <= got["highest"]
    assert "timed in alternation with scipy trf 2-point (3 rounds)" in "\n".join(
        report.headline_lines(h)
    )


def test_quick_plan_covers_every_solver_dtype_peer_and_mode(tmp_path):
    """What a quick run always does (its non-optional jobs, which no deadline skips)."""
    jobs, ref = plan.plan("quick", cases.Cases(), tmp_path)
    assert ref == cases.QUICK
    always = [job.fn for job in jobs if not job.optional]
    fits = [fn.keywords for fn in always if fn.func is runs.run_invlight]
    assert {kw.get("solver", "lm") for kw in fits} == set(plan.INVLIGHT_SOLVERS)
    assert {kw.get("dtype", "float64") for kw in fits} == {"float32", "float64"}
    assert any(kw.get("subsample") == plan.SCHEDULES[0] for kw in fits)
    # The default fit in process in both shadings (each mode's step cost), and in vertex
    # shading as a whole process.
    timing = {"sweep", "repeats", "budget_s"}
    defaults = [
        fn.args[0].describe["mode"]
        for fn in always
        if fn.func is runs.run_invlight and fn.keywords.keys() <= timing
    ]
    assert sorted(defaults) == ["fragment", "vertex"]
    jacs = {fn.keywords["jac"] for fn in always if fn.func is runs.run_scipy}
    assert jacs == {"2-point", "jax"}
    assert any(fn.func is runs.adam_sweep for fn in always)
    assert any(fn.func is process.process_rows for fn in always)
    assert any(fn.func is runs.interleaved for fn in always)
    optional = [job.fn.keywords for job in jobs if job.optional]
    assert all(s in [kw.get("subsample") for kw in fits + optional] for s in plan.SCHEDULES)


def test_headline_considers_every_invlight_row():
    def row(method, seconds, error, **kw):
        base = dict(
            method=method, peer=not method.startswith("invlight"), dtype="float64",
            sweep="solver", seconds=seconds, param_error=error, steps=5, rtol=None,
            subsample=1.0, noise="none", free="no-cutoff", mode="fragment", status="converged",
            default=None,
        )  # fmt: skip
        return base | kw

    rows = [
        row("invlight-lm", 1.0, 1e-8, default=True, step_cost_in_forward_evals=9.5),
        row("invlight-lm", 0.3, 2e-5, dtype="float32", sweep="subsample", subsample=(1 / 16, 1)),
        row("invlight-lm", 0.1, 1e-3, sweep="quality"),  # misses the target
        row("scipy-trf-2point", 6.0, 1e-8),
        row("scipy-trf-jaxjac", 3.0, 1e-8),
        row("invlight-fit", 20.0, 1e-8, sweep="process", run="first", default=True),
        row("scipy-script", 10.0, 1e-8, sweep="process", run="first", agreement=1e-9),
    ]
    h = report.headline(rows)
    assert h["invlight_fastest"]["seconds"] == 0.3
    assert h["invlight_default"]["seconds"] == 1.0
    assert math.isclose(h["scipy_2point_over_invlight"], 20.0)
    assert math.isclose(h["scipy_jaxjac_over_default"], 3.0)
    assert h["default_step_cost_in_forward_evals_fragment"] == 9.5
    assert h["process_first"]["scipy_over_invlight"] == 0.5
    assert report.knob_text(rows[1]) == "subsample=0.0625,1"
    text = "\n".join(report.headline_lines(h))
    assert "scipy trf 2-point fastest to 1e-4 / invlight fastest to 1e-4 = 20.00×" in text
    assert "whole process, first run" in text and "scipy / invlight = 0.50×" in text


def test_measure_returns_the_median_run():
    """Timed runs after the warm-up; the result is the median-timed run's.  A warm-up that
    compiles nothing (plain Python here) is itself the first timed run."""
    sleeps = iter([0.3, 0.02, 0.15])
    calls = []

    def fn():
        calls.append(len(calls))
        time.sleep(next(sleeps))
        return calls[-1]

    out, timing = runs.measure(fn, repeats=3, budget_s=100.0)
    assert timing["repeats"] == 3 and timing["warm_up_timed"]
    assert out == 2 and math.isclose(timing["seconds"], timing["times"][2], rel_tol=1e-3)
    assert timing["peak_rss_mb"] >= timing["rss_before_mb"] > 0


def test_pareto_front():
    rows = [
        dict(param_error=1e-2, seconds=1.0),
        dict(param_error=1e-6, seconds=3.0),
        dict(param_error=1e-4, seconds=2.0),
        dict(param_error=1e-3, seconds=5.0),  # beaten by the 1e-4 row in both
    ]
    assert [r["seconds"] for r in report.pareto(rows)] == [3.0, 2.0, 1.0]


def test_bench_without_a_checkout_says_how_to_get_it(tmp_path, monkeypatch, capfd):
    site = tmp_path / "site-packages" / "fitters"
    site.mkdir(parents=True)
    monkeypatch.setattr(fitters, "__file__", str(site / "__init__.py"))
    assert cli(["bench", "--quick", "--out", str(tmp_path / "out")]) == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "source checkout" in err and "[bench]" in err
    assert not (tmp_path / "out").exists()


def test_the_benchmarks_use_public_apis_only():
    private = re.compile(r"^\s*(from|import)\s+(invlight|fitters|data_synth)\.?_", re.M)
    private_name = re.compile(r"^\s*from\s+(invlight|fitters|data_synth)\s+import\s+_", re.M)
    mine = [*sorted((BENCHMARKS / "bench").glob("*.py")), BENCHMARKS / "scipy_fit.py"]
    for path in mine:
        text = path.read_text()
        assert not private.search(text) and not private_name.search(text), path
