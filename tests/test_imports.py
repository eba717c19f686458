"""How invlight imports what it runs on (`invlight._imports`): JAX without reading the
metadata of every installed package (it must still find a ROCm plugin where one is
installed, and nothing else may see fewer distributions), and in the command's process
jaxlib's LAPACK without the scipy.linalg package (the same factorisations)."""

import importlib.metadata
import json
import subprocess
import sys
import threading

from invlight._imports import _only_rocm_candidates

# A fresh process: counts the METADATA files read while `import invlight` imports JAX,
# and reports which ROCm plugin extension JAX found.  The plugin's folder is last on the
# path: JAX stops at the first plugin it finds.
_IMPORT = """
import importlib.metadata, json, sys
sys.path.append(sys.argv[1])
original = importlib.metadata.distributions
reads = []
read_text = importlib.metadata.PathDistribution.read_text
def counted(self, name):
    if name == "METADATA":
        reads.append(self._normalized_name)
    return read_text(self, name)
importlib.metadata.PathDistribution.read_text = counted
import invlight
from jax._src.numpy import array_constructors
plugin = array_constructors.rocm_plugin_extension
print(json.dumps({
    "reads": reads,
    "plugin": None if plugin is None else plugin.__name__,
    "restored": importlib.metadata.distributions is original,
    "installed": len(list(original())),
}))
"""


def _fake_rocm_plugin(root):
    """A distribution named as JAX's ROCm plugins are, with the module JAX imports."""
    info = root / "jax_rocm9_plugin-0.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: jax-rocm9-plugin\nVersion: 0.1\n")
    package = root / "jax_rocm9_plugin"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "rocm_plugin_extension.py").write_text("")


def test_jax_reads_only_a_rocm_plugins_metadata_and_still_finds_it(tmp_path):
    _fake_rocm_plugin(tmp_path)
    out = subprocess.run(
        [sys.executable, "-c", _IMPORT, str(tmp_path)],
        capture_output=True,
        text=True,
        check=True,
    )
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert found["plugin"] == "jax_rocm9_plugin.rocm_plugin_extension"
    # (of found["installed"] distributions; invlight's own: its __version__)
    assert set(found["reads"]) == {"jax_rocm9_plugin", "invlight"}
    assert found["installed"] > 10
    assert found["restored"]


def test_only_the_importing_thread_sees_fewer_distributions(tmp_path):
    _fake_rocm_plugin(tmp_path)
    sys.path.insert(0, str(tmp_path))
    try:
        everything = sorted(d._normalized_name for d in importlib.metadata.distributions())
        seen = {}
        with _only_rocm_candidates():
            mine = [d._normalized_name for d in importlib.metadata.distributions()]
            other = threading.Thread(
                target=lambda: seen.update(
                    names=sorted(d._normalized_name for d in importlib.metadata.distributions())
                )
            )
            other.start()
            other.join()
        after = sorted(d._normalized_name for d in importlib.metadata.distributions())
    finally:
        sys.path.remove(str(tmp_path))
    assert "jax_rocm9_plugin" in everything and len(everything) > 10
    assert mine == ["jax_rocm9_plugin"]
    assert seen["names"] == everything
    assert after == everything


# The command's process: lean imports, then jaxlib's LAPACK, a Cholesky factorisation and
# an LU solve (lowered here: a kept executable calls the same kernels), then scipy.linalg.
_LAPACK = """
import json, sys
import numpy as np
import invlight
from invlight._imports import lean_imports
lean_imports()
invlight.initialize_lapack()
invlight.initialize_lapack()  # (again: nothing loaded twice)
alone = {m: m in sys.modules for m in ("scipy.linalg", "numpy.f2py", "numpy.testing")}
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
a = np.random.default_rng(0).standard_normal((6, 6))
a = a @ a.T + 6 * np.eye(6)
b = np.arange(6.0)
low = np.asarray(jax.jit(jnp.linalg.cholesky)(a))
x = np.asarray(jax.jit(jnp.linalg.solve)(a, b))
import scipy.linalg
from scipy.linalg import cython_lapack
print(json.dumps({
    "alone": alone,
    "cholesky": float(np.abs(low - np.linalg.cholesky(a)).max()),
    "solve": float(np.abs(x - np.linalg.solve(a, b)).max()),
    "same": cython_lapack is sys.modules["scipy.linalg.cython_lapack"],
    "scipy": float(np.abs(scipy.linalg.solve(a, b) - x).max()),
}))
"""


def test_the_commands_lapack_loads_without_the_scipy_linalg_package():
    out = subprocess.run(
        [sys.executable, "-c", _LAPACK], capture_output=True, text=True, check=True
    )
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert not any(found["alone"].values()), found["alone"]
    assert found["cholesky"] < 1e-12 and found["solve"] < 1e-12
    assert found["same"] and found["scipy"] < 1e-12
