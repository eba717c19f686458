"""`fit_many`: fit a collection of image sets, in parallel on one machine or on a Dask
cluster, yielding each set's result as it completes.

    for scene, r in fitters.fit_many(["sets/a", "sets/b/scene.json"], jobs=2):
        if isinstance(r, fitters.SetError):
            print(r.name, r.status, r)          # bad_input, internal_error or worker_died
        else:
            print(r.name, r.status, r.value("material.shininess"))

The work runs on `dask.distributed` workers: an existing `client` (a `Client` of any
cluster: `dask scheduler` / `dask worker`, dask-jobqueue, ...) or, by default, a
`LocalCluster` of `jobs` single-threaded worker processes (default: the number of cores)
started for the call and closed after it.  Workers load each scene from its path
themselves (nothing but the path crosses the wire; a `Scene` object is sent whole), switch
JAX to float64 (`jax_enable_x64`, as the `invlight` command does) and send back plain
data: the FIT.json dict.  A worker process keeps its compiled functions across the sets it
fits (see `_Shared`), and uses JAX's persistent compilation cache (`compilation_cache`).

Nothing is lost: bad input is a `SetError` for that set and the rest go on; a set whose
worker dies (killed, out of memory) is retried once on another worker
(`distributed.scheduler.allowed-failures` = 1 on the embedded cluster; on your own
cluster its scheduler's setting decides) and is a `SetError` "worker_died" if that fails
too.  Stopping the iteration (or Ctrl-C while it waits) cancels what has not finished and
closes the embedded cluster.

Dask is imported only here, when `fit_many` runs: `fitters.fit` never needs it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import inspect
import json
import logging
import math
import os
import socket
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import CancelledError
from pathlib import Path

import numpy as np

from invlight import InvlightError, Scene, scene_file, scene_to_dict

from ._params import parse_name

__all__ = ["FINAL", "SetError", "SetFit", "fit_many", "expand_inputs", "set_names"]

# A FIT.json with one of these statuses is complete: `--resume` keeps it.
FINAL = ("converged", "max_steps", "failed")
# Exit code of one set, by status; the run's code is the most serious of them (SEVERITY).
CODES = {
    "converged": 0,
    "max_steps": 3,
    "failed": 3,
    "interrupted": 130,
    "bad_input": 2,
    "internal_error": 1,
    "worker_died": 1,
}
SEVERITY = (1, 130, 2, 3, 0)  # most serious first


def exit_code(statuses: Iterable[str]) -> int:
    codes = {CODES.get(s, 3) for s in statuses}
    return next((c for c in SEVERITY if c in codes), 0)


# --- what comes back ----------------------------------------------------------------------


@dataclasses.dataclass
class SetFit:
    """One set's finished fit, as plain data: `fit` is its FIT.json dict (with `source`:
    the scene and the content hash of its files, and `run`: the worker's seconds).

    It answers like a `FitResult` for reading: `parameters`, `stats` (a dict), `warnings`,
    `converged`, `value(name)`, `to_json()`."""

    name: str
    fit: dict
    seconds: float
    worker: str = ""

    @property
    def parameters(self) -> list[dict]:
        return self.fit["parameters"]

    @property
    def stats(self) -> dict:
        return self.fit["stats"]

    @property
    def warnings(self) -> list[str]:
        return self.fit.get("warnings", [])

    @property
    def status(self) -> str:
        return str(self.stats["status"])

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def value(self, name: str) -> float:
        return next(p["value"] for p in self.parameters if p["name"] == name)

    def to_json(self) -> dict:
        return self.fit


class SetError(Exception):
    """A set that gave no fit: `status` is "bad_input" (its message is the one line the
    `invlight` command prints), "internal_error" (a bug), "worker_died" (its worker died
    twice) or "cancelled"."""

    def __init__(self, name: str, status: str, message: str, seconds: float = math.nan):
        super().__init__(message)
        self.name, self.status, self.message, self.seconds = name, status, message, seconds

    def __reduce__(self):
        return (SetError, (self.name, self.status, self.message, self.seconds))


# --- inputs: files, folders, globs; names; content hashes --------------------------------


def expand_inputs(items: Iterable) -> list:
    """Scene files, set folders, globs (expanded here when the shell did not) and folders
    of set folders, in order; a `Scene` passes through.  A path that names nothing stays,
    so that its set is reported, not dropped."""
    out = []
    for item in items:
        if isinstance(item, Scene):
            out.append(item)
            continue
        text = str(item)
        path = Path(text)
        if not path.exists() and glob.has_magic(text):
            matches = sorted(glob.glob(text))
            out += [scene_file(m) for m in matches] or [path]
        elif path.is_dir() and not (path / "scene.json").is_file():
            subs = sorted(p.parent for p in path.glob("*/scene.json"))
            out += [p / "scene.json" for p in subs] or [path]
        else:
            out.append(scene_file(path))
    return out


def _base_name(item, i: int) -> str:
    if isinstance(item, Scene):
        return item.root.name if item.root is not None and item.root.name else f"set{i:03d}"
    p = Path(item)
    name = p.parent.name if p.name == "scene.json" else p.stem
    return name or f"set{i:03d}"


def set_names(items) -> list[str]:
    """One folder name per set: its folder's name (or the scene file's stem), made unique
    by -2, -3, ... in order."""
    names, seen = [], set()
    for i, item in enumerate(items):
        base = _base_name(item, i).replace(os.sep, "_")
        name, k = base, 1
        while name in seen:
            k += 1
            name = f"{base}-{k}"
        seen.add(name)
        names.append(name)
    return names


def content_hash(item) -> str | None:
    """sha256 over scene.json's bytes, the mesh file's bytes and each image file's bytes
    (a `Scene`: over its records, mesh arrays and image files); None when they cannot be
    read (the fit then reports why)."""
    h = hashlib.sha256()
    try:
        if isinstance(item, Scene):
            h.update(json.dumps(scene_to_dict(item), sort_keys=True).encode())
            for a in (item.mesh.vertices, item.mesh.faces, item.vertex_normals):
                h.update(np.ascontiguousarray(a).tobytes())
            images = [item.image_path(i) for i in range(len(item.views))]
        else:
            path = Path(item)
            raw = path.read_bytes()
            h.update(raw)
            data = json.loads(raw)
            root = path.parent
            h.update((root / data.get("mesh", "mesh.ply")).read_bytes())
            images = [root / v["image"] for v in data["views"]]
        for image in images:
            h.update(Path(image).read_bytes())
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    return h.hexdigest()


def completed(fit_json: Path, sha256: str | None) -> dict | None:
    """The FIT.json at `fit_json` when it is complete (parses, a final status) and was made
    from files with content hash `sha256`; else None."""
    if sha256 is None:
        return None
    try:
        data = json.loads(fit_json.read_text(encoding="utf-8"))
        ok = data["source"]["sha256"] == sha256 and data["stats"]["status"] in FINAL
        _ = data["parameters"], data["stats"]["rmse"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return data if ok else None


# --- compiled code shared between sets ------------------------------------------------


class _Shared(Scene):
    """A Scene that equals every other `_Shared` of the same compile key.

    The fitter's jitted functions hold the scene as a static argument (the values it does
    not fit are constants of the compiled code, so that shading specialises), and a Scene
    compares by identity: every set would be traced and compiled again (3-6 s each, against
    about 1 s of solving).  The key is everything the scene holds except the starting
    values of the scalars the fit moves (which enter as arguments): the records' other
    values, the shading, the views' cameras and sizes, the mesh's arrays and the free
    list.  Sets with one key then share compiled code; the results are the same numbers
    (a test).  One case bakes a free scalar's start into the code: a parameter the
    identifiability check holds at its scene value.  A fit that reports one is redone on
    the plain scene (`_fit_one`).
    """

    def __eq__(self, other):
        key = self.__dict__.get("_key")
        if self is other:
            return True
        return key is not None and isinstance(other, _Shared) and other.__dict__.get("_key") == key

    def __hash__(self):
        key = self.__dict__.get("_key")
        return id(self) if key is None else hash(key)


def _compile_key(scene: Scene, free, hold) -> str | None:
    if free == "auto" or free == ["auto"]:
        return None  # which groups `auto` frees is the fitter's business: no sharing
    groups = list(scene.free if free is None else free)
    held = set(hold or ())
    d = scene_to_dict(scene)
    for group in groups:
        kind, light, field, _ = parse_name(group)
        record = d["lights"][light] if kind == "lights" else d[kind]
        value = record[field]
        if isinstance(value, list):
            record[field] = [v if f"{group}[{k}]" in held else None for k, v in enumerate(value)]
        elif group not in held:
            record[field] = None
    for v in d["views"]:
        v.pop("image")
    d.pop("mesh")
    d["free"], d["hold"] = groups, sorted(held)
    h = hashlib.sha256(json.dumps(d, sort_keys=True).encode())
    for a in (scene.mesh.vertices, scene.mesh.faces, scene.vertex_normals):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _shared(scene: Scene, free, hold):
    try:
        key = _compile_key(scene, free, hold)
    except (KeyError, IndexError, ValueError, TypeError):
        key = None  # a bad free list: the fit itself says what is wrong
    if key is None:
        return scene
    s = _Shared(**{f.name: getattr(scene, f.name) for f in dataclasses.fields(Scene)})
    object.__setattr__(s, "_key", key)
    return s


# --- the worker side --------------------------------------------------------------------


_CACHE: list = []  # non-empty once this worker process has turned the cache on (or tried)


def _init_worker(cache=True) -> None:
    """Program-level switches of a worker process: float64 on, as `invlight fit` has, and
    JAX's persistent compilation cache (`invlight.enable_compilation_cache`) when `cache`
    says so: True (the worker's own `compilation_cache_dir()`, which honours its
    INVLIGHT_CACHE_DIR / INVLIGHT_NO_CACHE), a folder, or False (off).  The cache is
    process-wide and made once: a worker that has it on keeps it."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    if cache is not False and not _CACHE:
        from invlight import enable_compilation_cache

        # A folder that cannot be written: the worker compiles as usual (the CLI warns).
        _CACHE.append(enable_compilation_cache(None if cache is True else cache) or "on")


def _fit_one(job: dict) -> dict:
    """Fit one set on a worker; returns plain data: {"fit": FIT.json dict, "seconds",
    "worker"} or {"error": one line, "status": "bad_input" | "internal_error"}."""
    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        _init_worker(job.get("cache", True))
        import fitters
        from invlight import check_free, load_images, load_scene

        options = dict(job["options"])
        scene = job["scene"] if job["scene"] is not None else load_scene(job["path"])
        images = load_images(scene)
        free = options.get("free")
        if job.get("free_option") and free not in (None, "auto"):
            options["free"] = free = list(check_free(free, len(scene.lights), "--free"))
        result, out = None, None
        if job.get("share", True):
            result = fitters.fit(_shared(scene, free, options.get("hold")), images, **options)
            out = result.to_json()
            if any(p.get("held") for p in out["parameters"]):
                result = None  # a gauge baked a start into shared code: fit it on its own
        if result is None:
            result = fitters.fit(scene, images, **options)
            out = result.to_json()
        if job.get("select") and result.converged:
            out["model_selection"] = fitters.select_terms(scene, images, full=result, **options)
    except InvlightError as e:
        return {"error": str(e), "status": "bad_input", "seconds": time.perf_counter() - t0}
    except Exception as e:  # a bug: reported for this set, the others go on
        return {
            "error": f"{type(e).__name__}: {e}",
            "status": "internal_error",
            "seconds": time.perf_counter() - t0,
        }
    seconds = time.perf_counter() - t0
    out["source"] = {"scene": job["path"], "sha256": job["sha256"]}
    out["run"] = {"seconds": seconds, "worker": worker}
    return {"fit": out, "seconds": seconds, "worker": worker}


# --- the client side --------------------------------------------------------------------


def default_jobs() -> int:
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


def _plugin(cache=True):
    """A worker plugin that sets the worker's switches (`_init_worker(cache)`) and imports
    the fitter as the worker starts (defined here so that dask is imported only when
    needed)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class InvlightWorker(WorkerPlugin):
        name = "invlight-worker"

        def __init__(self, cache):
            self.cache = cache

        def setup(self, worker):
            _init_worker(self.cache)
            import fitters  # noqa: F401  (warm: the first set does not pay the import)

    return InvlightWorker(cache)


# The embedded cluster's settings: a task whose worker dies is retried once; and glibc's
# own malloc trimming in the workers, not Dask's MALLOC_TRIM_THRESHOLD_=65536 (which gives
# memory back to the system after every fit step's arrays: ~1.5x the time of a set, in
# page faults).  Dask's OMP/MKL/OPENBLAS_NUM_THREADS=1 stay: one core per worker.
_LOCAL_CONFIG = {
    "distributed.scheduler.allowed-failures": 1,
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}

# No dashboard, and the scheduler's HTTP server (which it starts even without one) on a
# free port of this machine's loopback, not Dask's 8787 (when that is taken: a warning).
_NO_DASHBOARD = {"dashboard_address": "127.0.0.1:0", "scheduler_kwargs": {"dashboard": False}}


@contextlib.contextmanager
def local_client(jobs: int | None = None, **cluster_options):
    """A `Client` of a fresh `LocalCluster` of `jobs` single-threaded worker processes
    (a worker that dies has its task retried once), closed on exit."""
    import dask
    import distributed

    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise InvlightError(f"jobs: must be at least 1; got {jobs}")
    options = dict(
        n_workers=jobs,
        threads_per_worker=1,
        processes=True,
        silence_logs=logging.ERROR,
        **_NO_DASHBOARD,
    )
    options.update(cluster_options)
    with dask.config.set(_LOCAL_CONFIG):
        cluster = distributed.LocalCluster(**options)
    try:
        client = distributed.Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _check_options(fit_options: dict) -> None:
    from fitters import fit

    try:
        inspect.signature(fit).bind(None, None, **fit_options)
    except TypeError as e:
        raise TypeError(f"fit_many: {e}") from None
    for bad in ("images", "gbufs", "callback", "progress"):
        if bad in fit_options:
            raise TypeError(f"fit_many: {bad}= cannot be sent to workers")


def fit_many(
    scenes,
    *,
    client=None,
    jobs: int | None = None,
    names=None,
    retries: int = 1,
    select: bool = False,
    share_compiled: bool = True,
    compilation_cache=True,
    **fit_options,
) -> Iterator[tuple[object, SetFit | SetError]]:
    """Fit every scene of `scenes` (paths of scene.json files or set folders, globs, or
    `Scene` objects) and yield `(scene, result)` as each completes, in completion order:
    `scene` as given, `result` a `SetFit` (the FIT.json dict as plain data, read like a
    `FitResult`) or a `SetError` (an exception instance, not raised).

    `client`: a `dask.distributed.Client` to run on; None starts a `LocalCluster` of `jobs`
    worker processes (default: the number of cores) for this call.  `names`: one name per
    scene (default `set_names`).  `retries`: resubmissions of a task that raised (bad input
    is not retried: it is an answer).  `select`: add `model_selection` (`select_terms`) to
    converged fits.  `share_compiled`: let sets whose scenes differ only in the starting
    values share compiled code (`_Shared`).  `compilation_cache`: JAX's persistent
    compilation cache in the workers, so that a repeat run loads its compiled code: True
    (each worker's own default, as the `invlight` command's: $INVLIGHT_CACHE_DIR or
    ~/.cache/invlight/xla), a folder, or False.  `fit_options` go to `fitters.fit`
    (solver, dtype, free, max_steps, ...).
    """
    free_option = fit_options.pop("_free_option", False)  # the CLI's: errors name --free
    _check_options(fit_options)
    items = expand_inputs([scenes] if isinstance(scenes, str | os.PathLike | Scene) else scenes)
    names = set_names(items) if names is None else list(names)
    if len(names) != len(items):
        raise ValueError(f"fit_many: {len(names)} names for {len(items)} scenes")
    if not items:
        return
    jobs_list = [
        {
            "name": name,
            "path": None if isinstance(item, Scene) else str(item),
            "scene": item if isinstance(item, Scene) else None,
            "sha256": content_hash(item),
            "options": fit_options,
            "select": select,
            "share": share_compiled,
            "cache": compilation_cache,
            "free_option": free_option,
        }
        for item, name in zip(items, names)
    ]
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(local_client(jobs))
        yield from _run(client, items, jobs_list, retries, compilation_cache)


def _run(client, items, jobs_list, retries, cache):
    import distributed

    try:
        client.register_plugin(_plugin(cache))
    except Exception:  # an old or locked-down cluster: tasks set the switch themselves
        pass
    token = os.urandom(4).hex()
    futures = {}
    for item, job in zip(items, jobs_list):
        f = client.submit(
            _fit_one, job, key=f"invlight-fit-{job['name']}-{token}", pure=False, retries=retries
        )
        futures[f] = (item, job)
    pending = set(futures)
    try:
        for f in distributed.as_completed(list(futures)):
            pending.discard(f)
            item, job = futures[f]
            yield item, _outcome(f, job)
    finally:
        if pending:
            with contextlib.suppress(Exception):
                client.cancel(list(pending), force=True)


def _outcome(future, job) -> SetFit | SetError:
    import distributed

    name = job["name"]
    try:
        out = future.result()
    except distributed.KilledWorker:
        return SetError(name, "worker_died", "its worker died twice (killed, or out of memory)")
    except CancelledError:
        return SetError(name, "cancelled", "cancelled")
    except Exception as e:  # the task raised past _fit_one's guard (e.g. unpicklable)
        return SetError(name, "internal_error", f"{type(e).__name__}: {e}")
    if "error" in out:
        return SetError(name, out["status"], out["error"], out.get("seconds", math.nan))
    return SetFit(name, out["fit"], out["seconds"], out.get("worker", ""))


# --- the summary --------------------------------------------------------------------------


def summary_row(name: str, scene, result, *, resumed: bool = False, fit_path=None) -> dict:
    """One summary row: name, status, fit quality (FIT.json's stats.fit_quality.verdict,
    when the fit reports one), rmse, seconds, steps, error, and each fitted value with its
    standard error.  `result` is a SetFit, a SetError or a FIT.json dict."""
    row = {
        "name": name,
        "scene": None if scene is None else str(scene),
        "status": None,
        "fit_quality": None,
        "rmse": None,
        "seconds": None,
        "steps": None,
        "error": None,
        "resumed": resumed,
        "fit": None if fit_path is None else str(fit_path),
        "parameters": {},
    }
    if isinstance(result, SetError):
        row.update(status=result.status, error=result.message)
        if math.isfinite(result.seconds):
            row["seconds"] = result.seconds
        return row
    fit = result.fit if isinstance(result, SetFit) else result
    stats = fit.get("stats", {})
    quality = stats.get("fit_quality")
    if isinstance(quality, dict):
        quality = quality.get("verdict")
    seconds = result.seconds if isinstance(result, SetFit) else None
    if seconds is None:
        seconds = (fit.get("run") or {}).get("seconds", stats.get("seconds"))
    row.update(
        status=stats.get("status"),
        fit_quality=quality,
        rmse=stats.get("rmse"),
        seconds=seconds,
        steps=stats.get("steps"),
        parameters={
            p["name"]: {"value": p["value"], "stderr": p["stderr"]} for p in fit["parameters"]
        },
    )
    return row


_COLUMNS = (
    "name",
    "status",
    "fit_quality",
    "rmse",
    "seconds",
    "steps",
    "error",
    "resumed",
    "scene",
)


def write_summary(out_dir, rows: list[dict], **extra) -> tuple[Path, Path]:
    """DIR/summary.json (the rows, and `extra`) and DIR/summary.csv (one row per set: the
    columns of _COLUMNS, then `<parameter>` and `<parameter> stderr` for every parameter
    any set fitted), both written atomically."""
    import csv
    import io

    from invlight import write_atomically

    from ._result import write_json

    out_dir = Path(out_dir)
    params: list[str] = []
    for row in rows:
        params += [p for p in row["parameters"] if p not in params]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_COLUMNS, *(c for p in params for c in (p, f"{p} stderr"))])
    for row in rows:
        cells = ["" if row.get(c) is None else row[c] for c in _COLUMNS]
        for p in params:
            v = row["parameters"].get(p, {})
            cells += ["" if v.get(k) is None else repr(float(v[k])) for k in ("value", "stderr")]
        w.writerow(cells)
    csv_path, json_path = out_dir / "summary.csv", out_dir / "summary.json"
    text = buf.getvalue()
    write_atomically(csv_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    write_json(
        json_path,
        {
            "format": "invlight.summary/1",
            "sets": rows,
            "counts": counts,
            "exit_code": exit_code(r["status"] for r in rows),
            **extra,
        },
    )
    return csv_path, json_path
