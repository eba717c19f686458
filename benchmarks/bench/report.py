"""The outputs: results.json, results.md (one markdown table writer for every table) and
tradeoff.png (seconds against parameter error, log-log, the Pareto front marked)."""

from __future__ import annotations

import io
import math
import statistics
from pathlib import Path

from matplotlib.figure import Figure

import fitters
import invlight

from .cases import TARGET

# --- the headline ---------------------------------------------------------------------------


def _comparable(r, target=TARGET) -> bool:
    """An in-process row on the headline's problem that reached the target."""
    return (
        r.get("param_error") is not None
        and r["param_error"] <= target
        and r.get("status") != "error"
        and r.get("noise") == "none"
        and r.get("free") == "no-cutoff"
        and r.get("mode") == "fragment"
        and r.get("sweep") not in ("process", "interleaved")
    )


def headline(rows) -> dict:
    """Fastest time to param_error <= TARGET by method family, on the no-cutoff free set;
    the whole-process ratios; the default fit's step cost in both modes."""
    ok = [r for r in rows if _comparable(r)]

    def fastest(pred, among=ok):
        hits = [r for r in among if pred(r)]
        return min(hits, key=lambda r: r["seconds"]) if hits else None

    def ratio(a, b):
        return a["seconds"] / b["seconds"] if a and b else None

    def brief(r):
        keys = ("method", "dtype", "sweep", "seconds", "param_error", "steps")
        return None if r is None else {k: r.get(k) for k in keys}

    inv = fastest(lambda r: not r["peer"])
    default = fastest(lambda r: bool(r.get("default")))
    two = fastest(lambda r: r["method"] == "scipy-trf-2point")
    exact = fastest(lambda r: r["method"] == "scipy-trf-jaxjac")
    h = dict(
        target=TARGET,
        free="no-cutoff",
        invlight_fastest=brief(inv),
        invlight_default=brief(default),
        scipy_2point_fastest=brief(two),
        scipy_jaxjac_fastest=brief(exact),
        adam_fastest=brief(fastest(lambda r: r["method"] == "optax-adam")),
        scipy_2point_over_invlight=ratio(two, inv),
        scipy_jaxjac_over_invlight=ratio(exact, inv),
        scipy_2point_over_default=ratio(two, default),
        scipy_jaxjac_over_default=ratio(exact, default),
        goal_fastest=20.0,  # the goals (#11): scipy 2-point / invlight
        goal_default=10.0,
    )
    for mode in ("fragment", "vertex"):
        d = [r for r in rows if r.get("default") and r.get("mode") == mode
             and r.get("step_cost_in_forward_evals")]  # fmt: skip
        d.sort(key=lambda r: r.get("sweep") == "process")  # an in-process row if any
        h[f"default_step_cost_in_forward_evals_{mode}"] = (
            d[0]["step_cost_in_forward_evals"] if d else None
        )
    for r in rows:  # the ratios of `runs.interleaved`, round by round
        if r.get("sweep") == "interleaved" and r.get("ratios"):
            h["interleaved_" + ("fast" if r.get("quality") == "fast" else "default")] = dict(
                rounds=len(r["ratios"]),
                invlight_seconds=r["seconds"],
                scipy_2point_over_invlight=statistics.median(r["ratios"]),
                lowest=min(r["ratios"]),
                highest=max(r["ratios"]),
            )
    proc = [r for r in rows if r.get("sweep") == "process" and r.get("status") != "error"]
    for run in ("first", "repeat"):
        got = {r["method"]: r for r in proc if r.get("run") == run}
        a, b = got.get("invlight-fit"), got.get("scipy-script")
        h[f"process_{run}"] = dict(
            invlight_fit_seconds=a and a["seconds"],
            scipy_script_seconds=b and b["seconds"],
            scipy_over_invlight=ratio(b, a),
            agreement=b and b.get("agreement"),
        )
    return h


def headline_lines(h) -> list[str]:
    def s(r):
        if r is None:
            return f"did not reach {TARGET:g}"
        return f"{r['seconds']:.3g} s ({r['method']}, {r['dtype']}, {r['steps']} steps)"

    def x(v):
        return "n/a" if v is None else f"{v:.2f}×"

    def f(v, spec=".1f"):
        return "n/a" if v is None else format(v, spec)

    lines = [
        f"Free set: {h['free']} (the same scalars, start and residual for every method); "
        f"target param_error <= {h['target']:g}.",
        "",
        f"- invlight fastest: {s(h['invlight_fastest'])}",
        f"- invlight default fit (lm, float64, no options): {s(h['invlight_default'])}",
        f"- scipy trf 2-point fastest: {s(h['scipy_2point_fastest'])}",
        f"- scipy trf with the JAX Jacobian fastest: {s(h['scipy_jaxjac_fastest'])}",
        f"- optax Adam fastest: {s(h['adam_fastest'])}",
        f"- the default fit's step, in forward evaluations of the residual: fragment "
        f"{f(h.get('default_step_cost_in_forward_evals_fragment'))}, vertex "
        f"{f(h.get('default_step_cost_in_forward_evals_vertex'))}",
    ]
    for name, what in (("default", "the default fit"), ("fast", "`--quality fast`")):
        p = h.get(f"interleaved_{name}")
        if p:
            lines.append(
                f"- timed in alternation with scipy trf 2-point ({p['rounds']} rounds): {what} "
                f"{f(p['invlight_seconds'], '.3g')} s, **scipy / invlight = "
                f"{x(p['scipy_2point_over_invlight'])}** (the median of the rounds' ratios; "
                f"{x(p['lowest'])} to {x(p['highest'])})"
            )
    for run in ("first", "repeat"):
        p = h.get(f"process_{run}")
        if p and p["scipy_over_invlight"] is not None:
            cache = "empty JAX cache" if run == "first" else "the cache the first run left"
            lines.append(
                f"- whole process, {run} run ({cache}): `invlight fit` "
                f"{f(p['invlight_fit_seconds'])} s, scipy script "
                f"{f(p['scipy_script_seconds'])} s: **scipy / invlight = "
                f"{x(p['scipy_over_invlight'])}** (values agree to {f(p['agreement'], '.1e')})"
            )
    lines += [
        "",
        f"**scipy trf 2-point fastest to 1e-4 / invlight fastest to 1e-4 = "
        f"{x(h['scipy_2point_over_invlight'])}** (goal: {h['goal_fastest']:g}× or more); "
        f"scipy trf JAX Jacobian / invlight fastest = {x(h['scipy_jaxjac_over_invlight'])}; "
        f"against the default fit: **2-point {x(h['scipy_2point_over_default'])}** (goal: "
        f"{h['goal_default']:g}× or more), JAX Jacobian {x(h['scipy_jaxjac_over_default'])}.",
    ]
    return lines


# --- tables -----------------------------------------------------------------------------------


def fmt(x, spec=".3g") -> str:
    if x is None:
        return ""
    if isinstance(x, bool):
        return "yes" if x else ""
    if isinstance(x, float):
        return "inf" if math.isinf(x) else format(x, spec)
    if isinstance(x, list | tuple):  # a coarse-to-fine subsample schedule
        return ",".join(f"{v:g}" for v in x)
    return str(x)


_QUIET = dict(subsample=1.0, mode="fragment", noise="none", lights=1)


def knob_text(r) -> str:
    """The row's knobs that differ from the default fit's, e.g. "subsample=0.0625,1"."""
    keys = ("subsample", "rtol", "tol", "mode", "noise", "quality", "learning_rate", "lights")
    return " ".join(
        f"{k}={fmt(r[k])}" for k in keys if r.get(k) is not None and _QUIET.get(k) != r[k]
    )


def _fwd_ms(r) -> str:
    f = r.get("forward_seconds")
    return "" if f is None else f"{1e3 * f:.2f}"


def _status(r) -> str:
    return f"error: {r['error'][:80]}" if r.get("error") else fmt(r.get("status"))


ROWS = (
    ("sweep", "sweep"), ("method", "method"), ("peer", "peer"), ("default", "default"),
    ("free", "free"), ("dtype", "dtype"), ("knobs", knob_text), ("pixels", "pixels"),
    ("s", "seconds"), ("compile s", "compile_seconds"), ("runs", "repeats"), ("steps", "steps"),
    ("s/step", "seconds_per_step"), ("step / fwd", "step_cost_in_forward_evals"),
    ("fwd ms", _fwd_ms), ("param err", "param_error"), ("worst", "worst_parameter"),
    ("rmse", "rmse"), ("peak MB", "peak_rss_mb"), ("status", _status),
)  # fmt: skip
PROCESS = (
    ("run", "run"), ("method", "method"), ("default", "default"), ("mode", "mode"),
    ("pixels", "pixels"), ("wall s", "seconds"), ("runs", "repeats"),
    ("each s", lambda r: ", ".join(f"{x:.2f}" for x in r.get("seconds_all") or ())),
    ("solve s", "solve_seconds"), ("steps", "steps"),
    ("step / fwd", "step_cost_in_forward_evals"), ("fwd ms", _fwd_ms),
    ("param err", "param_error"), ("agreement", "agreement"), ("peak MB", "peak_rss_mb"),
    ("status", _status), ("command", "command"),
)  # fmt: skip
SCALING = (
    ("study", "study"), ("free", "n_free"), ("lights", "lights"), ("views", "views"),
    ("size", "width"), ("pixels", "pixels"), ("fit s", "seconds"), ("steps", "steps"),
    ("s/step", "seconds_per_step"), ("step s", "step_seconds"), ("fwd ms", _fwd_ms),
    ("param err", "param_error"), ("peak MB", "peak_rss_mb"),
    ("process peak MB", "process_peak_rss_mb"), ("status", _status), ("note", "note"),
)  # fmt: skip


def table(rows, columns) -> list[str]:
    """A markdown table: `columns` is ((header, row key or function of the row), ...)."""
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [c(r) if callable(c) else fmt(r.get(c)) for _, c in columns]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return lines


NOTES = (
    "seconds: median of the timed runs after one warm-up run (`runs` of them; quick mode "
    "and long rows stop early once the timed runs pass a budget: at least one; a warm-up "
    "in which JAX compiled nothing counts as the first); compile s: the warm-up's excess "
    "over that median.",
    "invlight's seconds are the whole of `fitters.fit` (the start and end Jacobians, "
    "gauges and uncertainties included); s/step is the time inside its solver loops per "
    "step (`result.stats` solve_seconds / steps, of the median-timed run); step / fwd is "
    "that in units of one jitted forward evaluation (fwd ms) of the same residual.",
    "default: the fit `invlight fit SET` runs with no flags (lm, float64, every pixel).",
    "interleaved: scipy trf 2-point, the default fit and `--quality fast` (each warm from "
    "its own row) timed in turn, round after round, their order rotated: the headline's "
    "alternation ratios are the median of each round's scipy / invlight, which a machine "
    "whose speed drifts between rows (by a quarter within one run here) does not move.",
    "subsample=0.0625,1 (and the like): fitters' coarse-to-fine schedule, one fit that "
    "solves on 1/16 of the covered pixels, then refines on all of them.",
    "scipy: least_squares(method='trf', x_scale='jac') on u (fitters' unconstrained "
    "coordinates), on `fitters.Residuals`, float64 and jitted; steps = nfev; its Jacobians "
    "cost one forward evaluation per free scalar (2-point) or one jitted jax.jacfwd.",
    "optax-adam: Adam on 0.5 mean(r^2) in u, one jitted lax.scan; the learning rate is the "
    "sweep's lowest final cost (sweep adam-lr).",
    "Whole process: fresh processes, wall seconds from start to exit (imports, loading, "
    "G-buffers, compiling, solving, writing), the median of `runs` (the two methods "
    "interleaved; `each s` lists them); first with an empty JAX compilation cache "
    "(JAX_COMPILATION_CACHE_DIR a new folder per method and run), repeat with the cache "
    "the first one left. "
    "scipy's script is benchmarks/scipy_fit.py (trf with bounds, jax.jacfwd); its step / fwd "
    "is solve seconds / nfev.  agreement: the largest relative difference between the two "
    "fits' values.",
    "param err: the largest relative error over the free parameters against the truth; "
    "worst: which parameter.  peak MB: the process's resident memory during a timed run, "
    "sampled by psutil (all of the process, not the fit's increment).",
    "free 'all' rows fit the cutoff too (invlight only: annealed, then searched), 'no-cutoff' "
    "rows hold it at its true value; the headline uses 'no-cutoff' rows only.",
)


def _loads(x) -> str:
    return ", ".join(f"{v:.2f}" for v in x) if x else "?"


def markdown(record: dict) -> str:
    m, ref = record["machine"], record["reference"]
    rows = [r for r in record["rows"] if r.get("sweep") != "process"]
    process = [r for r in record["rows"] if r.get("sweep") == "process"]
    lines = [
        "# invlight bench" + (" (quick)" if record.get("quick") else ""),
        "",
        f"Machine: {m.get('processor', 'processor not recorded')}, "
        f"{m['usable_cores']} usable cores (os.cpu_count() {m['cpu_count']}), "
        f"load average at start {_loads(m['load_average'])}, at end "
        f"{_loads(record.get('load_average_end'))}; {m['memory_total_gb']} GB; "
        f"jax {m['jax']}, optimistix {m['optimistix']}, scipy {m['scipy']}; {m['platform']}; "
        f"wall {record.get('wall_seconds', 0):.0f} s.",
        "",
        f"Reference: {ref['description']}",
        "",
        "## Headline",
        "",
        *headline_lines(record["headline"]),
        "",
        "## Rows",
        "",
        *table(rows, ROWS),
    ]
    if process:
        lines += ["", "## Whole process", "", *table(process, PROCESS)]
    if record.get("scaling"):
        lines += ["", "## Scaling", "", *table(record["scaling"], SCALING)]
    if record.get("skipped"):
        lines += ["", f"Skipped (past the quick deadline): {len(record['skipped'])} jobs."]
    lines += ["", "## Notes", "", *(f"- {n}" for n in NOTES)]
    return "\n".join(lines) + "\n"


# --- the plot ---------------------------------------------------------------------------------


def pareto(rows):
    """Rows no other row beats in both seconds and param_error, by increasing error."""
    front, best = [], math.inf
    for r in sorted(rows, key=lambda r: (r["param_error"], r["seconds"])):
        if r["seconds"] < best:
            front.append(r)
            best = r["seconds"]
    return front


def plot(rows) -> bytes:
    """tradeoff.png: seconds against parameter error, one series per method."""
    pts = [
        r for r in rows
        if r.get("seconds") and r.get("param_error") is not None
        and math.isfinite(r["param_error"]) and r.get("status") != "error"
        and r.get("sweep") != "process"
    ]  # fmt: skip
    fig = Figure(figsize=(8, 5.5), dpi=110)
    ax = fig.add_subplot()
    colours = [f"C{i}" for i in range(10)]
    for i, m in enumerate(sorted({r["method"] for r in pts})):
        for free, marker in (("no-cutoff", "o"), ("all", "s")):
            sel = [r for r in pts if r["method"] == m and r["free"] == free]
            if sel:
                c = colours[i % 10]
                ax.scatter(
                    [max(r["param_error"], 1e-16) for r in sel], [r["seconds"] for r in sel],
                    color=c, marker=marker, facecolors=c if free == "no-cutoff" else "none",
                    label=m if free == "no-cutoff" else f"{m} (free: all)", s=36,
                )  # fmt: skip
    front = pareto([r for r in pts if r["free"] == "no-cutoff" and r.get("noise") == "none"])
    if front:
        x = [max(r["param_error"], 1e-16) for r in front]
        y = [r["seconds"] for r in front]
        ax.step(x, y, where="post", color="k", ls="--", lw=1, label="Pareto front (no-cutoff)")
        ax.scatter(x, y, s=120, facecolors="none", edgecolors="k")
    ax.axvline(TARGET, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("param_error (largest relative error over the free parameters)")
    ax.set_ylabel("seconds (median, after compilation)")
    ax.set_title("invlight bench: time against accuracy")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_outputs(out: Path, record: dict) -> None:
    """results.json, results.md and tradeoff.png, each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    record["headline"] = headline(record["rows"])
    fitters.write_json(out / "results.json", fitters.finite_json(record))
    text, png = markdown(record), plot(record["rows"])
    invlight.write_atomically(out / "results.md", lambda tmp: tmp.write_text(text))
    invlight.write_atomically(out / "tradeoff.png", lambda tmp: tmp.write_bytes(png))
