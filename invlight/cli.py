"""The `invlight` command: synth, render, check, fit and bench.

This module does argument parsing and I/O only; it is the one place where invlight, the
fitters and data_synth meet.  Exit codes: 0 success, 2 bad input (one line on stderr,
`error: ...`; for `check`, a camera that does not match its image), 3 a fit that did not
converge (its FIT.json is still written), 4 fitted, but the model does not explain the
images (FIT.json's `stats.fit_quality.verdict` is "poor"; FIT.json is still written), 130
interrupted (Ctrl-C), 1 an internal error (a bug: please report it; --debug shows the
traceback).  Nothing is written over a file the command did not make, unless --force.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import signal
import sys
import threading
from pathlib import Path

from ._errors import InvlightError

EXIT_BAD_INPUT = 2
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130
EXIT_POOR_FIT = 4  # fitted, but the model does not explain the images


class _Help(argparse.RawDescriptionHelpFormatter):
    """Help with each option's default shown, where it has one worth saying."""

    def _get_help_string(self, action):
        text = action.help or ""
        unsaid = action.default is None or action.default is False
        if not unsaid and action.default != argparse.SUPPRESS and "default" not in text:
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other bad input
        raise InvlightError(f"{self.prog}: {message}")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 128x96; got {text!r}") from None
    return w, h


def _steps(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0; got {text!r}")
    return n


def _scale(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0; got {text!r}")
    return x


def _positive(text: str) -> int:
    n = _steps(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1; got {text!r}")
    return n


def _view_list(text: str) -> tuple[str, ...]:
    """View indices or image names separated by commas (`fit` checks them against the scene)."""
    items = tuple(x.strip() for x in text.split(","))
    if not all(items):
        raise argparse.ArgumentTypeError(f"expected I[,I...], e.g. 2 or 0,3; got {text!r}")
    return items


def _fractions(text: str) -> tuple[float, ...]:
    """Numbers separated by commas (`fit` checks that they are an ascending schedule)."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a fraction or an ascending list of them, e.g. 0.0625,1; got {text!r}"
        ) from None


def _parser() -> argparse.ArgumentParser:
    from fitters import LOSSES, QUALITIES, SOLVERS  # (every command imports them anyway)

    from ._scene import SHADINGS

    p = _Parser(prog="invlight", description=__doc__.split("\n")[0], formatter_class=_Help)
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    command = lambda name, text: sub.add_parser(  # noqa: E731
        name, help=text, description=text, formatter_class=_Help
    )

    s = command("synth", "write a synthetic image set (scene.json, mesh, images, truth.json)")
    s.add_argument("--preset", help="the preset's name (see --list)")
    s.add_argument("--list", action="store_true", help="list the presets, one a line")
    s.add_argument("--out", type=Path, help="the folder to write the set into")
    s.add_argument("--seed", type=int, default=0, help="seed of the start's perturbation and noise")
    s.add_argument(
        "--noise",
        default="none",
        help="the camera's noise, a comma-separated list of: none, gaussian:SIGMA (linear "
        "units), poisson:PHOTONS, exposure:SCALE, bits:8|16, ldr|hdr, linear|srgb "
        "(e.g. poisson:1000,srgb)",
    )
    s.add_argument(
        "--format", choices=("exr", "png", "tiff"), help="image files (default: the preset's)"
    )
    s.add_argument("--views", type=int, help="number of views (default: the preset's)")
    s.add_argument("--size", type=_size, help="image size in pixels, WxH (default: the preset's)")
    s.add_argument("--shading", choices=SHADINGS, help="shading mode (default: the preset's)")
    s.add_argument("--force", action="store_true", help="write over existing files in --out")

    r = command("render", "render every view of a scene with its parameters")
    r.add_argument("scene", type=Path, help="scene.json, or the image set's folder")
    r.add_argument(
        "--out", type=Path, required=True, help="folder: each view goes to OUT/<its image path>"
    )
    r.add_argument("--mode", choices=SHADINGS, help="shading mode (default: the scene's)")
    r.add_argument("--force", action="store_true", help="write over existing images")

    c = command("check", "check each view's camera against its image (no fit)")
    c.add_argument("scene", type=Path, help="scene.json, or the image set's folder")

    f = command("fit", "fit the free parameters of a scene (or a collection) to its images")
    f.epilog = (
        "examples:\n"
        "  invlight fit sets/a --out a.json                 one set (its folder or scene.json)\n"
        "  invlight fit sets/a --out a.json --quality fast  float32, coarse-to-fine\n"
        "  invlight fit 'sets/*' --out fits/ --jobs 2       a collection, two workers\n"
        "exit codes: 0 fitted and the model explains the images; 2 bad input (one line on\n"
        "stderr); 3 not converged; 4 fitted, but the model does not explain the images\n"
        "(FIT.json's stats.fit_quality says why); 130 interrupted; 1 internal error.\n"
        "FIT.json is written for 0, 3, 4 and 130."
    )
    f.add_argument("scene", type=Path, nargs="+", help="scene files, set folders or globs")
    f.add_argument(
        "--out",
        type=Path,
        required=True,
        help="FIT.json for one set; a folder for a collection (<set>/fit.json, summary.csv/json)",
    )
    # Collections (several scenes, a glob, a folder of sets, or any of these three flags):
    # --out is a folder of <set>/fit.json and summary.csv / summary.json.
    f.add_argument(
        "--jobs",
        type=_positive,
        help="a collection's local worker processes (default: the number of cores)",
    )
    f.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="fit a collection on the Dask cluster of this scheduler (host:port)",
    )
    f.add_argument(
        "--resume",
        action="store_true",
        help="skip sets whose fit.json is complete and made from the same files",
    )
    f.add_argument(
        "--solver",
        choices=SOLVERS,
        default="lm",
        help="Levenberg-Marquardt, Dogleg, Gauss-Newton, BFGS or Adam",
    )
    f.add_argument(
        "--quality",
        choices=QUALITIES,
        help="a speed/accuracy preset: fast = float32 on 1/16 then 1/4 of the pixels, "
        "balanced = float32, accurate = float64 (the default fit)",
    )
    f.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        help="the solve's working precision (default float64; the analysis is always float64)",
    )
    f.add_argument(
        "--subsample",
        type=_fractions,
        metavar="F[,F...]",
        help="fit on this fraction of the covered pixels; an ascending list is a "
        "coarse-to-fine schedule (default 1: every pixel)",
    )
    f.add_argument(
        "--free",
        nargs="+",
        metavar="GROUP",
        help="parameter groups to fit, e.g. material.diffuse lights.0.attenuation, or 'auto' "
        "(everything the images determine); default: the scene's `free`",
    )
    f.add_argument("--max-steps", type=_steps, default=400, help="solver steps at most, all stages")
    f.add_argument("--mode", choices=SHADINGS, help="shading mode (default: the scene's)")
    f.add_argument(
        "--loss",
        choices=LOSSES,
        default="linear",
        help="robust loss of the residuals (huber or cauchy for views that do not fit)",
    )
    f.add_argument(
        "--loss-scale",
        type=_scale,
        default=0.05,
        help="residual (linear colour units) where huber/cauchy start to discount",
    )
    f.add_argument("--report", type=Path, help="folder: per-view PNGs and a cost plot")
    f.add_argument("--force", action="store_true", help="--report may write over files")
    f.add_argument(
        "--drop-views",
        type=_view_list,
        metavar="I[,I...]",
        help="leave out these views (indices from 0, or image paths as scene.json names them)",
    )
    f.add_argument(
        "--select",
        action="store_true",
        help="also compare nested models (without specular, spot exponent, k1, k2) by BIC",
    )
    f.add_argument("--quiet", action="store_true", help="no progress display")
    f.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache (default: on, in "
        "$INVLIGHT_CACHE_DIR or ~/.cache/invlight/xla; INVLIGHT_NO_CACHE=1 also turns it off)",
    )
    # The progress bar even when stderr is not a terminal (for tests and log files).
    f.add_argument("--progress", action="store_true", help=argparse.SUPPRESS)

    b = command("bench", "the speed/accuracy benchmark (from a source checkout)")
    b.add_argument(
        "--out", type=Path, required=True, help="folder: results.json, results.md, tradeoff.png"
    )
    b.add_argument("--quick", action="store_true", help="the quick run (3-5 minutes)")
    return p


def _check_writable(path: Path, option: str, kind: str) -> None:
    """Fail fast, before any work is done, when `path` cannot be written.

    `kind` says what `path` is to be: a "file", a "folder" to write into, or "either".  It
    need not exist yet; missing parents will be created, so what is checked is that the
    nearest existing ancestor of what will be created is a folder we may write in.
    """
    where = f"{option} {str(path)!r}"
    try:
        path = path.absolute()
        if kind == "folder" and path.exists() and not path.is_dir():
            raise InvlightError(f"{where}: exists and is not a folder")
        if kind == "file" and path.is_dir():
            raise InvlightError(f"{where}: is a folder; name the file to write")
        existing = path if path.is_dir() else path.parent
        while not existing.exists():  # the root always exists
            existing = existing.parent
    except OSError as e:  # a name too long, a loop of links, ...
        raise InvlightError(f"{where}: {e.strerror or e}") from None
    if not existing.is_dir():
        raise InvlightError(f"{where}: cannot be created, {str(existing)!r} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InvlightError(f"{where}: cannot write in {str(existing)!r} (permission denied)")


def _synth(a) -> int:
    import data_synth

    if a.list:
        print("\n".join(data_synth.describe_presets()))
        return 0
    if not a.preset or not a.out:
        raise InvlightError("synth: --preset and --out are required (or --list)")
    _check_writable(a.out, "--out", "folder")
    s = data_synth.make(
        a.preset,
        seed=a.seed,
        noise=a.noise,
        views=a.views,
        size=a.size,
        format=a.format,
        shading=a.shading,
    )
    s.write(a.out, force=a.force)
    print(f"wrote {a.out}/scene.json, truth.json and {len(s.images)} images ({s.noise})")
    return 0


def _render(a) -> int:
    from ._gbuffer import gbuffer
    from ._image import write_image
    from ._render import render
    from ._scene import load_scene, scene_file

    _check_writable(a.out, "--out", "folder")
    scene = load_scene(scene_file(a.scene))
    _refuse_overwrite([a.out / view.image for view in scene.views], a.force, "render")
    gbufs = []
    for i, view in enumerate(scene.views):  # the slow part; show progress on big sets
        gbufs.append(
            gbuffer(
                scene.mesh,
                view.view,
                view.projection,
                view.width,
                view.height,
                scene.vertex_normals,
            )
        )
        _progress("ray casting", i + 1, len(scene.views))
    images = render(scene, mode=a.mode, gbufs=gbufs)
    for i, (view, image) in enumerate(zip(scene.views, images)):
        write_image(a.out / view.image, image, encoding=view.encoding)
        _progress("writing", i + 1, len(scene.views))
    return 0


def _refuse_overwrite(paths, force: bool, command: str) -> None:
    """Refuse (exit 2, the file named) to write over an existing file, unless --force."""
    if force:
        return
    for path in paths:
        if os.path.lexists(path):
            raise InvlightError(
                f"{path}: exists; {command} writes over existing files only with --force"
            )


def _drop_views(scene, images, items):
    """The scene and images without the views `items` names (indices or image paths)."""
    drop = set()
    for item in items:
        if item.isdigit():
            i = int(item)
            if i >= len(scene.views):
                raise InvlightError(
                    f"--drop-views {item}: the scene has views 0 to {len(scene.views) - 1}"
                )
        else:
            names = [v.image for v in scene.views]
            if item not in names:
                raise InvlightError(f"--drop-views {item!r}: no view has this image")
            i = names.index(item)
        drop.add(i)
    if len(drop) == len(scene.views):
        raise InvlightError("--drop-views: would leave no view to fit")
    kept = [i for i in range(len(scene.views)) if i not in drop]
    return scene.replace(views=[scene.views[i] for i in kept]), [images[i] for i in kept]


def _protect_inputs(out: Path, scene, scene_path: Path) -> None:
    """`fit --out` must not name the scene, its mesh or any of its images."""
    inputs = {Path(scene_path).absolute(): "the scene file"}
    inputs[((scene.root or Path()) / scene.mesh_path).absolute()] = "the scene's mesh"
    for i, view in enumerate(scene.views):
        inputs[scene.image_path(i).absolute()] = f"the image of views[{i}]"
    target = out.absolute()
    for path, what in inputs.items():
        same = target == path
        try:
            same = same or (target.exists() and path.exists() and target.samefile(path))
        except OSError:
            pass
        if same:
            raise InvlightError(f"--out {str(out)!r}: is {what}; name a new file")


def _camera_checks(scene, images, gbufs) -> None:
    """The camera checks before a fit: a bad camera is an error, a doubtful one a warning."""
    from ._check import check_cameras

    checks = check_cameras(scene, images, gbufs)
    for c in checks:
        if c.verdict == "bad":
            raise InvlightError(c.message)
    for c in checks:
        if c.verdict in ("warn", "blank"):
            print(f"warning: {c.message}", file=sys.stderr)


def _check(a) -> int:
    from ._check import check_cameras, format_checks
    from ._render import gbuffers
    from ._scene import load_images, load_scene, scene_file

    scene = load_scene(scene_file(a.scene))
    images = load_images(scene)
    checks = check_cameras(scene, images, gbuffers(scene))
    print(format_checks(checks))
    for c in checks:
        if c.verdict != "ok":
            kind = "error" if c.verdict == "bad" else "warning"
            print(f"{kind}: {c.message}", file=sys.stderr)
    return EXIT_BAD_INPUT if any(c.verdict == "bad" for c in checks) else 0


def _progress(what: str, done: int, total: int) -> None:
    if total >= 4 and sys.stderr.isatty():
        sys.stderr.write(f"\r{what} {done}/{total}" + ("\n" if done == total else ""))


class _FitProgress:
    """A fit's progress on stderr, from `fitters.fit`'s callback: a tqdm bar of steps
    (out of --max-steps) with the stage, the cost and the step's size."""

    def __init__(self, enabled: bool, max_steps: int):
        self.enabled, self.max_steps, self.bar = enabled, max_steps, None

    def __enter__(self):
        if self.enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=self.max_steps, unit="step", file=sys.stderr, leave=False)
        return self

    def __call__(self, p) -> None:
        if self.bar is not None:
            self.bar.set_description_str(p.stage or "fit", refresh=False)
            self.bar.set_postfix_str(f"cost {p.cost:.6e}, |dz| {p.step_size:.2e}", refresh=False)
            self.bar.update(p.step - self.bar.n)

    def __exit__(self, *exc_info):
        if self.bar is not None:
            self.bar.close()


class _CtrlC:
    """Ctrl-C during a fit stops it within a second, with exit code 130.

    The first Ctrl-C raises KeyboardInterrupt, as always: `fitters.fit` catches it in its
    step loop and returns its best point so far, which is then written as a FIT.json marked
    interrupted.  If the fit has not returned GRACE seconds after the signal (its final
    analysis may still have to compile), or at a second Ctrl-C, the process exits at once,
    having written nothing.  The clock starts when the signal arrives, not when Python gets
    round to handling it (which waits for whatever C call is running, such as a compile):
    the signal wakes a thread through `signal.set_wakeup_fd`.
    """

    GRACE = 0.8  # seconds

    def __init__(self):
        self._lock = threading.Lock()
        self._done = False
        self._pipe = None

    def __enter__(self):
        engaged = (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        )
        if engaged:  # else someone else handles Ctrl-C (or ignores it): leave it to them
            self._pipe = os.pipe()
            os.set_blocking(self._pipe[1], False)
            self._old_fd = signal.set_wakeup_fd(self._pipe[1], warn_on_full_buffer=False)
            threading.Thread(target=self._watch, args=(self._pipe[0],), daemon=True).start()
        return self

    def __exit__(self, *exc_info):
        with self._lock:  # the fit has returned: nothing exits early now, FIT.json is whole
            self._done = True
        if self._pipe is not None:
            signal.set_wakeup_fd(self._old_fd)
            os.close(self._pipe[1])  # the watcher reads end-of-file, closes its end, returns

    def _watch(self, fd: int) -> None:
        interrupts = 0
        try:
            while byte := os.read(fd, 1):
                if byte[0] != signal.SIGINT:
                    continue
                interrupts += 1
                if interrupts > 1:
                    self._leave()
                timer = threading.Timer(self.GRACE, self._leave)
                timer.daemon = True  # a normal exit does not wait for it
                timer.start()
        finally:
            os.close(fd)

    def _leave(self) -> None:
        with self._lock:
            if self._done:
                return
            try:  # os.write, not sys.stderr: the main thread may hold the stream's lock
                os.write(2, b"\ninterrupted\n")
            except OSError:
                pass
            os._exit(EXIT_INTERRUPTED)


def _fit(a) -> int:
    if _is_collection(a):
        return _fit_many(a)
    a.scene = a.scene[0]
    import jax

    import fitters

    from ._scene import check_free, load_images, load_scene, scene_file

    # Every check that needs no computing comes first: a bad path fails in a second, not
    # after the fit.
    scene_path = scene_file(a.scene)
    _check_writable(a.out, "--out", "file")
    if a.out.absolute() == scene_path.absolute():
        raise InvlightError(f"--out {str(a.out)!r}: is the scene file itself")
    if a.report:
        _check_writable(a.report, "--report", "folder")
    jax.config.update("jax_enable_x64", True)
    _compilation_cache(a)
    scene = load_scene(scene_path)
    _protect_inputs(a.out, scene, scene_path)
    images = load_images(scene)
    if a.drop_views:
        scene, images = _drop_views(scene, images, a.drop_views)
    if a.report:
        names = [f"view_{i:03d}.png" for i in range(len(scene.views))] + ["cost.png"]
        _refuse_overwrite([a.report / n for n in names], a.force, "fit --report")
    from ._render import gbuffers

    gbufs = gbuffers(scene)  # computed once: the camera checks and the fit share them
    _camera_checks(scene, images, gbufs)
    options = _fit_options(a)
    free = a.free
    if free == ["auto"]:
        free = "auto"
    elif free is not None:  # errors name the option, not the scene's `free`
        free = list(check_free(free, len(scene.lights), "--free"))
    progress = _FitProgress(a.progress or (not a.quiet and sys.stderr.isatty()), a.max_steps)
    with _CtrlC(), progress:
        result = fitters.fit(scene, images, gbufs=gbufs, free=free, callback=progress, **options)
    out = result.to_json()
    quality = result.stats.fit_quality
    if a.select and result.converged:
        with _CtrlC():
            out["model_selection"] = fitters.select_terms(scene, images, full=result, **options)
    fitters.write_json(a.out, out)
    if a.report:
        fitters.write_report(a.report, scene, [im[..., :3] for im in images], result)
    st = result.stats
    print(
        f"{st.status.name} after {st.steps} steps in {st.seconds:.2f} s, "
        f"rmse {st.rmse:.3g}; wrote {a.out}"
    )
    if quality:
        print(
            f"fit quality: {quality['verdict']}: residual rms {quality['residual_rms']:.3g}, "
            f"noise floor {quality['noise_floor']:.3g}, reduced chi2 "
            f"{quality['reduced_chi2_vs_floor']:.3g}"
        )
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if st.status is fitters.Status.interrupted:
        return EXIT_INTERRUPTED
    if not result.converged:
        return EXIT_NOT_CONVERGED
    return EXIT_POOR_FIT if quality and quality["verdict"] == "poor" else 0


def _fit_options(a) -> dict:
    """`fitters.fit`'s options from the command line, but for the free groups."""
    import fitters

    options = dict(fitters.QUALITIES[a.quality]) if a.quality else {}
    if a.dtype:
        options["dtype"] = a.dtype
    if a.subsample:
        options["subsample"] = a.subsample
    options.update(solver=a.solver, max_steps=a.max_steps, mode=a.mode, loss=a.loss)
    options["loss_scale"] = a.loss_scale
    return options


def _compilation_cache(a) -> None:
    """JAX's persistent compilation cache on, unless --no-cache (or INVLIGHT_NO_CACHE)."""
    from ._cache import enable_compilation_cache

    problem = None if a.no_cache else enable_compilation_cache()
    if problem:
        print(f"warning: {problem}", file=sys.stderr)


def _is_collection(a) -> bool:
    """Whether `fit` runs over a collection: several scenes, a glob or a folder of sets, or
    a collection's flag.  One scene with --out FILE.json is the single fit, as ever."""
    if len(a.scene) > 1 or a.jobs is not None or a.scheduler or a.resume:
        return True
    text = str(a.scene[0])
    try:
        if not a.scene[0].exists():
            return glob.has_magic(text)
        # A folder holding a scene.json (even a broken one) is one set: its errors are
        # the single fit's to report.
        folder = a.scene[0].is_dir() and a.scene[0].suffix.lower() != ".json"
        return folder and not (a.scene[0] / "scene.json").exists()
    except OSError:  # e.g. a name too long: the single fit reports it
        return False


def _fit_many(a) -> int:
    """`fit` over a collection: DIR/<set>/fit.json as each set finishes, then DIR/summary.csv
    and DIR/summary.json; the exit code is the most serious among the sets (1, 2, 3, 0) and
    130 on Ctrl-C, which keeps every finished fit.json."""
    import time

    import fitters

    t0 = time.perf_counter()
    if a.out.suffix.lower() == ".json":
        raise InvlightError(
            f"--out {str(a.out)!r}: several image sets need a folder (it gets <set>/fit.json "
            "and summary.csv)"
        )
    _check_writable(a.out, "--out", "folder")
    if a.report:
        raise InvlightError("--report: not available for several image sets")
    items = fitters.expand_inputs(a.scene)
    names = fitters.set_names(items)
    options = _fit_options(a)
    if a.free == ["auto"]:
        options["free"] = "auto"
    elif a.free is not None:
        options.update(free=list(a.free), _free_option=True)

    rows: dict[str, dict] = {}
    todo = []
    for item, name in zip(items, names):
        fit_path = a.out / name / "fit.json"
        done = fitters.completed(fit_path, fitters.content_hash(item)) if a.resume else None
        if done is not None:
            rows[name] = fitters.summary_row(name, item, done, resumed=True, fit_path=fit_path)
        else:
            todo.append((item, name))

    from tqdm import tqdm

    show = a.progress or (not a.quiet and sys.stderr.isatty())
    bar = tqdm(
        total=len(items), initial=len(rows), unit="set", desc="fit", file=sys.stderr,
        disable=not show, dynamic_ncols=True,
    )  # fmt: skip
    failures, interrupted = 0, False
    writing = None  # (name, item) of a set whose fit.json is written but not yet recorded

    def say(line: str) -> None:  # a line per failure as it happens, above the bar
        if show:
            tqdm.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)

    _compilation_cache(a)  # one warning here when this machine's folder cannot be used
    client = None
    results = iter(())
    try:
        if todo and a.scheduler:
            import distributed

            try:
                client = distributed.Client(a.scheduler, timeout="20s")
            except (OSError, TimeoutError, ValueError) as e:
                raise InvlightError(f"--scheduler {a.scheduler!r}: cannot connect ({e})") from None
        results = fitters.fit_many(
            [item for item, _ in todo],
            names=[name for _, name in todo],
            client=client,
            jobs=a.jobs,
            select=a.select,
            compilation_cache=not a.no_cache,  # workers: their own folder (this one locally)
            **options,
        )
        for item, r in results:
            fit_path = a.out / r.name / "fit.json"
            if isinstance(r, fitters.SetFit):
                writing = (r.name, item)
                fitters.write_json(fit_path, r.fit)
                rows[r.name] = fitters.summary_row(r.name, item, r, fit_path=fit_path)
                writing = None
                if not r.converged:
                    failures += 1
                    say(f"{r.status}: {r.name}: {r.stats.get('steps')} steps; wrote {fit_path}")
            else:
                rows[r.name] = fitters.summary_row(r.name, item, r)
                failures += 1
                say(f"{'error' if r.status == 'bad_input' else r.status}: {r.name}: {r.message}")
            bar.set_postfix_str(f"{failures} failed" if failures else "", refresh=False)
            bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if hasattr(results, "close"):
            results.close()  # cancels what is left, closes the embedded cluster
        if client is not None:
            client.close()
        bar.close()
    if writing is not None and writing[0] not in rows:  # Ctrl-C as its fit.json was written
        name, item = writing
        fit_path = a.out / name / "fit.json"
        done = fitters.completed(fit_path, fitters.content_hash(item))
        if done is not None:
            rows[name] = fitters.summary_row(name, item, done, fit_path=fit_path)
    ordered = [rows[n] for n in names if n in rows]
    unfinished = [n for n in names if n not in rows]
    csv_path, _ = fitters.write_summary(
        a.out, ordered, interrupted=interrupted, unfinished=unfinished,
        seconds=time.perf_counter() - t0,
    )  # fmt: skip
    counts: dict[str, int] = {}
    for row in ordered:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    told = ", ".join(f"{n} {s}" for s, n in counts.items()) or "none fitted"
    resumed = sum(row["resumed"] for row in ordered)
    print(
        f"{len(ordered)} of {len(items)} sets: {told}"
        + (f" ({resumed} kept from an earlier run)" if resumed else "")
        + f" in {time.perf_counter() - t0:.1f} s; wrote {csv_path}"
    )
    if interrupted:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return fitters.exit_code(row["status"] for row in ordered)


def _bench(a) -> int:
    """Runs the benchmark of the source checkout this package sits in (benchmarks/bench)."""
    import fitters

    folder = Path(fitters.__file__).resolve().parents[1] / "benchmarks"
    if not (folder / "bench" / "__init__.py").is_file():
        raise InvlightError(
            "bench: the benchmark ships with the source checkout, not the installed package; "
            "clone the repository and install it from there (`pip install -e '.[bench]'`), "
            "then run `invlight bench` (or `python -m bench` in benchmarks/)"
        )
    _check_writable(a.out, "--out", "either")
    sys.path.insert(0, str(folder))
    try:
        import bench
    except ImportError as e:
        raise InvlightError(f"bench: needs the bench extra, `pip install -e '.[bench]'` ({e})")
    bench.main(a.out, "quick" if a.quick else "full")
    return 0


COMMANDS = {"synth": _synth, "render": _render, "check": _check, "fit": _fit, "bench": _bench}


def main(argv=None) -> int:
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        a = _parser().parse_args(argv)
        return COMMANDS[a.command](a)
    except InvlightError as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # a bug, not the user's input
        if debug:
            raise
        print(
            f"internal error: {type(e).__name__}: {e} (run with --debug for a traceback)",
            file=sys.stderr,
        )
        return 1


def entry() -> None:
    """The `invlight` program: `main`, then straight out once its output is written.
    Interpreter teardown (JAX's and XLA's, about half a second) is work no one waits
    for: every file is complete and closed, the streams are flushed.  Its process runs
    invlight's code only, so it imports jaxlib's LAPACK and trimesh without what invlight
    never calls (`invlight._imports.lean_imports`)."""
    from ._imports import lean_imports

    lean_imports()
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
