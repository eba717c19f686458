"""Estimate a material (and a spotlight's falloff) from a synthesized image set.

    python examples/estimate_material.py [PRESET]

Synthesizes the preset (default: spot_sphere) with invlight's renderer, fits its free
parameters from a starting guess that is honestly off, and prints true, starting and
fitted values with standard errors.
"""

import sys

import data_synth
import fitters

preset = sys.argv[1] if len(sys.argv) > 1 else "spot_sphere"
synthetic = data_synth.make(preset, size=(64, 64), views=4, seed=0, noise="gaussian:0.002")
result = fitters.fit(synthetic.scene, list(synthetic.images))
st = result.stats

print(f"{preset}: {st.status.message} in {st.steps} steps, {st.seconds:.1f} s, rmse {st.rmse:.2e}")
print(f"{'parameter':28s} {'true':>10s} {'start':>10s} {'fitted':>10s} {'stderr':>9s}")
for p in result.parameters:
    true = fitters.Parameter.named(p["name"]).get(synthetic.truth)
    stderr = "n/a" if p["stderr"] is None else f"{p['stderr']:.1e}"
    note = "" if p["identifiable"] else "  (not identifiable)"
    print(f"{p['name']:28s} {true:10.4f} {p['start']:10.4f} {p['value']:10.4f} {stderr:>9s}{note}")
for w in result.warnings:
    print("warning:", w)
