"""The `invlight` command: synth, render, fit and bench.

This module does argument parsing and I/O only; it is the one place where invlight, the
fitters and data_synth meet.  Exit codes: 0 success, 2 bad input (one line on stderr,
`error: ...`), 3 a fit that did not converge (its FIT.json is still written), 130
interrupted (Ctrl-C), 1 an internal error (a bug: please report it; --debug shows the
traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._errors import InvlightError

EXIT_BAD_INPUT = 2
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other bad input
        raise InvlightError(f"{self.prog}: {message}")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 128x96; got {text!r}") from None
    return w, h


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="invlight", description=__doc__.split("\n")[0])
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("synth", help="write a synthetic image set with its truth")
    s.add_argument("--preset")
    s.add_argument("--list", action="store_true", help="list the presets")
    s.add_argument("--out", type=Path)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", default="none", help="none, gaussian:SIGMA, poisson:PHOTONS, ...")
    s.add_argument("--format", choices=("exr", "png", "tiff"))
    s.add_argument("--views", type=int)
    s.add_argument("--size", type=_size, help="WxH")
    s.add_argument("--shading", choices=("fragment", "vertex"))

    r = sub.add_parser("render", help="render every view of a scene")
    r.add_argument("scene", type=Path)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--mode", choices=("fragment", "vertex"))

    f = sub.add_parser("fit", help="fit the free parameters of a scene to its images")
    f.add_argument("scene", type=Path)
    f.add_argument("--out", type=Path, required=True)
    f.add_argument("--solver", choices=("lm", "dogleg", "gn", "bfgs", "adam"), default="lm")
    f.add_argument("--quality", choices=("fast", "balanced", "accurate"))
    f.add_argument("--dtype", choices=("float32", "float64"))
    f.add_argument("--free", nargs="+", help="parameter groups, or 'auto'")
    f.add_argument("--max-steps", type=int, default=400)
    f.add_argument("--mode", choices=("fragment", "vertex"))
    f.add_argument("--loss", choices=("linear", "huber", "cauchy"), default="linear")
    f.add_argument("--loss-scale", type=float, default=0.05)
    f.add_argument("--report", type=Path, help="write per-view PNGs and a cost plot here")
    f.add_argument("--quiet", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="the speed/accuracy benchmark")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--quick", action="store_true")
    return p


def _synth(a) -> int:
    import data_synth

    if a.list:
        print("\n".join(data_synth.describe_presets()))
        return 0
    if not a.preset or not a.out:
        raise InvlightError("synth: --preset and --out are required (or --list)")
    s = data_synth.make(
        a.preset,
        seed=a.seed,
        noise=a.noise,
        views=a.views,
        size=a.size,
        format=a.format,
        shading=a.shading,
    )
    s.write(a.out)
    print(f"wrote {a.out}/scene.json, truth.json and {len(s.images)} images ({s.noise})")
    return 0


def _render(a) -> int:
    from ._gbuffer import gbuffer
    from ._image import write_image
    from ._render import render
    from ._scene import load_scene

    scene = load_scene(a.scene)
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


def _progress(what: str, done: int, total: int) -> None:
    if total >= 4 and sys.stderr.isatty():
        sys.stderr.write(f"\r{what} {done}/{total}" + ("\n" if done == total else ""))


def _fit(a) -> int:
    import jax

    import fitters

    from ._scene import load_images, load_scene

    jax.config.update("jax_enable_x64", True)
    scene = load_scene(a.scene)
    images = load_images(scene)
    options = dict(fitters.QUALITIES[a.quality]) if a.quality else {}
    if a.dtype:
        options["dtype"] = a.dtype
    free = a.free
    if free is not None and free == ["auto"]:
        free = "auto"
    result = fitters.fit(
        scene,
        images,
        solver=a.solver,
        free=free,
        max_steps=a.max_steps,
        mode=a.mode,
        loss=a.loss,
        loss_scale=a.loss_scale,
        progress=not a.quiet and sys.stderr.isatty(),
        **options,
    )
    fitters.write_json(a.out, result.to_json())
    if a.report:
        fitters.write_report(a.report, scene, images, result)
    st = result.stats
    print(
        f"{st['status']} after {st['steps']} steps in {st['seconds']:.2f} s, "
        f"rmse {st['rmse']:.3g}; wrote {a.out}"
    )
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if st["status"] == "interrupted":
        return EXIT_INTERRUPTED
    return 0 if result.converged else EXIT_NOT_CONVERGED


def _bench(a) -> int:
    from fitters import bench

    bench.main(a.out, quick=a.quick)
    return 0


COMMANDS = {"synth": _synth, "render": _render, "fit": _fit, "bench": _bench}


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


if __name__ == "__main__":
    sys.exit(main())
