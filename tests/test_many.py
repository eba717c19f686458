"""`invlight fit` over a collection and `fitters.fit_many` (issue #13), on a real
`dask.distributed.LocalCluster` of two worker processes: a bad set among good ones, values
identical to single-set fits, a worker killed mid-run (once: retried; twice: reported),
Ctrl-C then `--resume`.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import data_synth
import fitters
from invlight.cli import main

distributed = pytest.importorskip("distributed")
dask = pytest.importorskip("dask")

ROOT = Path(__file__).resolve().parents[1]


def _make(folder: Path, preset="directional_emissive", seed=0, own=None, size=(32, 32)):
    """A set; with `own` (degrees), compiled code of its own: the fill light (the second,
    directional) becomes a spotlight of that cutoff pointing along its light, so that its
    cone holds the whole scene and the images are the same, but the cutoff is a constant
    of the products' code (a light's geometry and a fixed colour are its inputs)."""
    s = data_synth.make(preset, size=size, views=2, seed=seed)
    path = s.write(folder)
    if own is not None:
        data = json.loads(path.read_text())
        fill = data["lights"][1]
        assert fill["position"][3] == 0
        fill["spot_direction"] = [-x for x in fill["position"][:3]]
        fill["spot_cutoff"] = own
        path.write_text(json.dumps(data, indent=1))
    return path


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("collection")
    for i in range(3):
        _make(root / f"good{i}", seed=i)
    bad = root / "bad"
    _make(bad, seed=9)
    data = json.loads((bad / "scene.json").read_text())
    data["material"]["shininess"] = -3
    (bad / "scene.json").write_text(json.dumps(data))
    return root


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from fitters._many import _LOCAL_CONFIG, _NO_DASHBOARD  # the embedded cluster's

    # The workers' own cache (which they inherit the folder of) empty: a set of code of
    # its own (`_make`'s `own`) compiles, as the tests that kill a worker mid-fit need.
    saved = os.environ.get("INVLIGHT_CACHE_DIR")
    os.environ["INVLIGHT_CACHE_DIR"] = str(tmp_path_factory.mktemp("worker-cache"))
    try:
        with dask.config.set(_LOCAL_CONFIG):
            c = distributed.LocalCluster(
                n_workers=2, threads_per_worker=1, processes=True, silence_logs=50, **_NO_DASHBOARD
            )
    finally:
        if saved is None:
            del os.environ["INVLIGHT_CACHE_DIR"]
        else:
            os.environ["INVLIGHT_CACHE_DIR"] = saved
    client = distributed.Client(c)
    yield client
    client.close()
    c.close()


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_a_bad_set_is_reported_and_the_others_match_single_fits(sets, cluster, tmp_path, capfd):
    out = tmp_path / "out"
    address = cluster.scheduler_info()["address"]
    argv = ["fit", str(sets / "*"), "--out", str(out), "--scheduler", address]
    assert main(argv) == 2  # the most serious among the sets: bad input
    _, stderr = capfd.readouterr()
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: bad: ") and "shininess" in lines[0]

    summary = _summary(out)
    rows = {r["name"]: r for r in summary["sets"]}
    assert sorted(rows) == ["bad", "good0", "good1", "good2"]
    assert rows["bad"]["status"] == "bad_input" and "shininess" in rows["bad"]["error"]
    assert not (out / "bad").exists()
    assert summary["exit_code"] == 2 and summary["counts"] == {"bad_input": 1, "converged": 3}
    with open(out / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["name"] for r in table] == ["bad", "good0", "good1", "good2"]

    for i in range(3):
        name = f"good{i}"
        got = json.loads((out / name / "fit.json").read_text())
        assert got["source"]["sha256"] and got["source"]["scene"].endswith("scene.json")
        single = fitters.fit(str(sets / name / "scene.json")).to_json()
        assert got["stats"]["status"] == single["stats"]["status"] == "converged"
        assert got["stats"]["steps"] == single["stats"]["steps"]
        assert [p["name"] for p in got["parameters"]] == [p["name"] for p in single["parameters"]]
        for p, q in zip(got["parameters"], single["parameters"]):
            np.testing.assert_allclose(p["value"], q["value"], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(p["stderr"], q["stderr"], rtol=1e-6)
            assert rows[name]["parameters"][p["name"]]["value"] == p["value"]
        row = next(r for r in table if r["name"] == name)
        assert float(row[got["parameters"][0]["name"]]) == got["parameters"][0]["value"]


def _kill_when_running(client, key_part: str, times: int, done: threading.Event):
    """Kill (SIGKILL) the worker process running the task whose key holds `key_part`,
    `times` times (each time on the worker that has it then)."""
    killed = []
    while len(killed) < times and not done.is_set():
        for address, keys in client.processing().items():
            if any(key_part in str(k) for k in keys):
                try:
                    pid = client.run(os.getpid, workers=[address])[address]
                except Exception:  # it is already going
                    continue
                if pid not in killed:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
        time.sleep(0.05)
    return killed


def _fit_while_killing(client, scene, name, times):
    done = threading.Event()
    results = []

    def consume():
        try:
            results.extend(fitters.fit_many([scene], client=client, names=[name]))
        finally:
            done.set()

    t = threading.Thread(target=consume)
    t.start()
    killed = _kill_when_running(client, f"invlight-fit-{name}-", times, done)
    t.join(timeout=240)
    assert not t.is_alive()
    client.wait_for_workers(2, timeout=60)  # the nannies bring the workers back
    return killed, results


def test_a_killed_worker_has_its_set_retried(cluster, tmp_path):
    # A set of its own key, so that it has to compile: it is surely running when killed.
    scene = _make(tmp_path / "slow", own=61.0)
    killed, results = _fit_while_killing(cluster, scene, "slow", times=1)
    assert len(killed) == 1
    [(_, r)] = results
    assert isinstance(r, fitters.SetFit) and r.converged, r
    assert r.worker.rsplit(":", 1)[1] != str(killed[0])


@pytest.mark.slow
def test_a_set_whose_worker_dies_twice_is_reported(cluster, tmp_path):
    scene = _make(tmp_path / "doomed", own=62.0)
    killed, results = _fit_while_killing(cluster, scene, "doomed", times=2)
    assert len(killed) == 2
    [(_, r)] = results
    assert isinstance(r, fitters.SetError) and r.status == "worker_died", r


@pytest.mark.slow  # (~18 s of the default run)
def test_ctrl_c_keeps_finished_fits_and_resume_does_the_rest(cluster, tmp_path):
    root = tmp_path / "sets"
    for i in range(6):  # each its own compiled code (~seconds): Ctrl-C comes mid-run
        _make(root / f"s{i}", seed=i, own=63.0 + i)
    out = tmp_path / "out"
    argv = ["fit", str(root), "--out", str(out), "--scheduler", cluster.scheduler_info()["address"]]
    proc = subprocess.Popen(
        [sys.executable, "-m", "invlight.cli", *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 180
    while not list(out.glob("*/fit.json")) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (stdout, stderr)
    summary = _summary(out)
    assert summary["interrupted"] is True and summary["unfinished"]
    finished = {r["name"] for r in summary["sets"]}
    assert finished and len(finished) < 6
    mtimes = {}
    for name in finished:  # every finished one is complete
        fit = json.loads((out / name / "fit.json").read_text())
        assert fit["stats"]["status"] == "converged"
        mtimes[name] = (out / name / "fit.json").stat().st_mtime_ns

    # Rewriting a file with the same bytes keeps the hash: the set is kept.
    changed = sorted(finished)[0]
    image = root / changed / "images" / "000.exr"
    image.write_bytes(image.read_bytes())  # same bytes: same hash, kept
    assert main([*argv, "--resume", "--quiet"]) == 0
    summary = _summary(out)
    rows = {r["name"]: r for r in summary["sets"]}
    assert sorted(rows) == [f"s{i}" for i in range(6)] and not summary["interrupted"]
    assert all(r["status"] == "converged" for r in rows.values())
    assert {n for n, r in rows.items() if r["resumed"]} == finished
    assert all((out / n / "fit.json").stat().st_mtime_ns == mtimes[n] for n in finished)

    # A changed scene is a changed set: refitted, though its fit.json is complete.
    data = json.loads((root / changed / "scene.json").read_text())
    data["material"]["shininess"] = data["material"]["shininess"] * 1.01
    (root / changed / "scene.json").write_text(json.dumps(data, indent=1))
    assert main([*argv, "--resume", "--quiet"]) == 0
    rows = {r["name"]: r for r in _summary(out)["sets"]}
    assert not rows[changed]["resumed"]
    assert sum(r["resumed"] for r in rows.values()) == 5


def _cache_entries(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir() if not p.name.endswith("-atime")}


def test_workers_keep_compiled_code_in_the_cache_for_the_next_run(tmp_path):
    # Fresh clusters (one worker each): the workers' cache is made once per process.
    scene = _make(tmp_path / "cached", own=70.0)  # code of its own: compiled here
    cache = tmp_path / "xla"
    [(_, first)] = fitters.fit_many([scene], jobs=1, compilation_cache=cache)
    assert isinstance(first, fitters.SetFit) and first.converged, first
    entries = _cache_entries(cache)
    assert entries  # the worker stored what it compiled
    [(_, again)] = fitters.fit_many([scene], jobs=1, compilation_cache=cache)
    assert _cache_entries(cache) == entries  # all loaded: nothing compiled anew
    assert again.parameters == first.parameters


@pytest.mark.slow
def test_no_cache_reaches_the_workers(tmp_path, monkeypatch):
    cache = tmp_path / "xla"
    monkeypatch.setenv("INVLIGHT_CACHE_DIR", str(cache))  # the local workers inherit it
    root = tmp_path / "sets"
    _make(root / "a", own=71.0)
    argv = ["fit", str(root), "--jobs", "1", "--quiet", "--out"]
    assert main([*argv, str(tmp_path / "out1"), "--no-cache"]) == 0
    assert not cache.exists()
    assert main([*argv, str(tmp_path / "out2")]) == 0 and _cache_entries(cache)


def test_one_scene_to_a_json_file_is_the_plain_fit_without_dask(sets, tmp_path):
    out = tmp_path / "fit.json"
    code = (
        "import sys; from invlight.cli import main; "
        f"rc = main(['fit', {str(sets / 'good0')!r}, '--out', {str(out)!r}, '--quiet']); "
        "assert 'distributed' not in sys.modules and 'dask' not in sys.modules; sys.exit(rc)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "source" not in json.loads(out.read_text())


def test_names_and_inputs(tmp_path):
    from fitters._many import exit_code, expand_inputs, set_names

    a = _make(tmp_path / "x" / "a")
    _make(tmp_path / "y" / "a")
    items = expand_inputs([tmp_path / "x", str(tmp_path / "y" / "*"), tmp_path / "nothing"])
    assert items[:2] == [a, tmp_path / "y" / "a" / "scene.json"]
    assert set_names(items) == ["a", "a-2", "nothing"]
    assert exit_code(["converged", "max_steps"]) == 3
    assert exit_code(["converged", "bad_input", "max_steps"]) == 2
    assert exit_code(["worker_died", "bad_input"]) == 1
    assert exit_code(["converged"]) == 0
