"""python -m bench [--quick] --out DIR   (with benchmarks/ on sys.path)"""

import argparse
import json
import sys
from pathlib import Path

import fitters

from . import main


def cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--kind", choices=("tiny", "quick", "full"), help="overrides --quick")
    ap.add_argument("--point", help="internal: one scaling point (a JSON spec)")
    a = ap.parse_args(argv)
    if a.point:
        import jax

        from .scaling import point

        jax.config.update("jax_enable_x64", True)
        print("@@" + json.dumps(fitters.finite_json(point(json.loads(a.point)))))
        return 0
    if a.out is None:
        ap.error("--out is required")
    main(a.out, a.kind or ("quick" if a.quick else "full"))
    return 0


if __name__ == "__main__":
    sys.exit(cli())
