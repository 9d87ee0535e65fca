"""torchppm.batch: manifests, per-pair outputs, resume, lock, backends (loop / pool / Dask) giving
identical results, a Dask worker killed mid-run, the CLI, and tiled certification."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from skimage import io

from benchmarks.batch import make_pairs
from torchppm import BSplineBasis, Domain, PlanarMap, certify
from torchppm.batch import SUMMARY_FIELDS, certify_tiled, read_manifest, register_many
from torchppm.batch import manifest as manifest_mod
from torchppm.batch import backends
from torchppm.batch.backends import connect, pool_context
from torchppm.batch.runner import LOCK_NAME
from torchppm._threads import torch_threads
from torchppm.cli import main

OPTS = dict(grid=6, levels=1, max_iter=15)
CLI_OPTS = ["--grid", "6", "--levels", "1", "--max-iter", "15", "--quiet"]


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    d = tmp_path_factory.mktemp("pairs")
    return make_pairs(str(d), 3, size=48, seed=0)


@pytest.fixture(scope="module")
def reference(pairs, tmp_path_factory):
    """In-process results of the 3 pairs."""
    return register_many(pairs, str(tmp_path_factory.mktemp("ref")), workers=1, progress=False, **OPTS)


@pytest.fixture(scope="module")
def cluster():
    """The LocalCluster of ``--scheduler local`` (:func:`torchppm.batch.backends.connect`)."""
    pytest.importorskip("distributed")
    client = connect("local", 2)
    try:
        yield client
    finally:
        lc = client.cluster
        client.close()
        lc.close()


def _same(a, b):
    assert [r["id"] for r in a] == [r["id"] for r in b]
    for x, y in zip(a, b):
        assert x["status"] == y["status"] == "ok" or x["status"] in ("ok", "skipped")
        for k in ("epe_mean", "epe_max", "k_max", "loss_after", "min_det_J"):
            assert x[k] == pytest.approx(y[k], abs=1e-9, rel=0), k
        assert x["folds"] == y["folds"] and x["globally_injective"] == y["globally_injective"]


# ------------------------------------------------------------------ results
def test_outputs_and_summary(reference):
    out = reference.out_dir
    assert reference.counts == {"ok": 3}
    for r in reference.records:
        assert r["status"] == "ok" and r["error"] is None and r["folds"] == 0 and r["certified"]
        assert r["epe_mean"] < 0.5 and r["loss_after"] < r["loss_before"]
        assert sorted(os.listdir(os.path.join(out, r["id"]))) == ["displacement.npy", "map.pt", "report.json"]
        disp = np.load(os.path.join(out, r["id"], "displacement.npy"))
        assert disp.shape == (48, 48, 2) and disp.dtype == np.float32
        PlanarMap.load(os.path.join(out, r["id"], "map.pt"))
    with open(os.path.join(out, "summary.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["id"] for r in rows] == ["p000", "p001", "p002"] and list(rows[0]) == list(SUMMARY_FIELDS)
    assert float(rows[1]["k_max"]) == pytest.approx(reference.records[1]["k_max"], rel=1e-12)
    with open(os.path.join(out, "summary.jsonl")) as fh:
        lines = [json.loads(line) for line in fh]
    assert lines == reference.records
    assert not os.path.exists(os.path.join(out, LOCK_NAME))


def test_pool_and_dask_match_loop(pairs, reference, cluster, tmp_path):
    with torch_threads(2):  # this process's OpenMP team exists before the pool forks
        torch.randn(512, 512) @ torch.randn(512, 512)
    pool = register_many(pairs, str(tmp_path / "pool"), workers=2, progress=False, **OPTS)
    assert pool.backend == "pool(2)"
    _same(pool.records, reference.records)
    dask = register_many(pairs, str(tmp_path / "dask"), client=cluster, progress=False, **OPTS)
    assert dask.backend.startswith("dask(")
    _same(dask.records, reference.records)
    for r in reference.records:  # the same bits, whichever process and allocator settings ran the pair
        ref = np.load(os.path.join(reference.out_dir, r["id"], "displacement.npy"))
        for s in (pool, dask):
            assert np.array_equal(np.load(os.path.join(s.out_dir, r["id"], "displacement.npy")), ref)


def test_spawned_pool_matches_loop(pairs, reference, tmp_path):
    pool = register_many(pairs, str(tmp_path / "spawn"), workers=2, progress=False, start_method="spawn", **OPTS)
    _same(pool.records, reference.records)


def test_pool_context_rules():
    fork = sys.platform.startswith("linux")
    assert pool_context("auto").get_start_method() == ("fork" if fork else "spawn")
    assert pool_context("auto", threads=2).get_start_method() == "spawn"
    assert pool_context("auto", threads=1, device="cuda:0").get_start_method() == "spawn"
    assert pool_context("spawn").get_start_method() == "spawn"
    with pytest.raises(ValueError, match="start_method.*one CPU thread"):
        pool_context("fork", threads=2)
    with pytest.raises(ValueError, match="start_method"):
        pool_context("threads")
    with pytest.raises(TypeError, match="start_method"):
        pool_context(1)


def test_pair_runs_on_one_thread(pairs, tmp_path, monkeypatch):
    """A pair's registration gets threads=1 unless the options say otherwise (the policy would
    pick 2 threads for a large pair, which a forked worker must not start)."""
    reg_mod = sys.modules["torchppm.register"]
    from torchppm.batch.task import run_pair

    seen = []
    real = reg_mod.register

    def spy(*a, **k):
        seen.append(k.get("threads"))
        return real(*a, **k)

    monkeypatch.setattr(reg_mod, "register", spy)
    row = read_manifest(pairs)[0]
    assert run_pair(row, str(tmp_path / "a"), dict(OPTS))["status"] == "ok"
    assert run_pair(row, str(tmp_path / "b"), dict(OPTS, threads=None))["status"] == "ok"
    assert run_pair(row, str(tmp_path / "c"), dict(OPTS, threads=2))["status"] == "ok"
    assert seen == [1, 1, 2]


def _worker_settings(dask_worker):
    import dask

    return (os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS"),
            dask.config.get("distributed.worker.profile.enabled"), dask.config.get("distributed.admin.tick.interval"))


def test_local_cluster_settings(cluster):
    """connect("local") workers: glibc's malloc defaults, one OpenMP thread, no profiler, a 500 ms
    tick; the settings apply to that cluster only (this process's Dask config is unchanged)."""
    import dask

    assert set(cluster.run(_worker_settings).values()) == {(None, "1", False, "500ms")}
    assert dask.config.get("distributed.worker.profile.enabled") is True
    assert dask.config.get("distributed.nanny.pre-spawn-environ")["MALLOC_TRIM_THRESHOLD_"] == 65536


def test_resume(pairs, reference, tmp_path):
    out = str(tmp_path / "out")
    shutil.copytree(reference.out_dir, out)
    shutil.rmtree(os.path.join(out, "p001"))
    os.mkdir(os.path.join(out, "p002.tmp-deadbeef"))  # left by a killed run
    s = register_many(pairs, out, workers=1, progress=False, **OPTS)
    assert [r["status"] for r in s.records] == ["skipped", "ok", "skipped"]
    _same(s.records, reference.records)
    assert not os.path.exists(os.path.join(out, "p002.tmp-deadbeef"))
    s = register_many(pairs, out, workers=1, progress=False, resume=False, **OPTS)
    assert s.counts == {"ok": 3}
    _same(s.records, reference.records)


def test_failing_pair_is_recorded(pairs, tmp_path):
    from torchppm.images import write_image

    base = os.path.dirname(pairs)
    write_image(str(tmp_path / "flat.png"), torch.full((1, 48, 48), 0.5))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))  # a truncated PNG
    rows = [{"id": "good", "fixed": os.path.join(base, "p000_fixed.png"),
             "moving": os.path.join(base, "p000_moving.png")},
            {"id": "flat", "fixed": str(tmp_path / "flat.png"), "moving": os.path.join(base, "p000_moving.png")},
            {"id": "broken", "fixed": str(tmp_path / "broken.png"), "moving": os.path.join(base, "p000_moving.png")}]
    s = register_many(rows, str(tmp_path / "out"), workers=1, progress=False, **OPTS)
    st = {r["id"]: r for r in s.records}
    assert st["good"]["status"] == "ok" and s.failed == 2
    assert st["flat"]["status"] == "error" and "constant" in st["flat"]["error"]
    assert st["broken"]["status"] == "error" and "cannot read" in st["broken"]["error"]
    assert sorted(os.listdir(tmp_path / "out")) == ["good", "summary.csv", "summary.jsonl"]


def test_benchmark_result_times(pairs, tmp_path):
    """benchmarks/batch.py times each result by wrapping the backend functions, then restores them."""
    from benchmarks.batch import result_times

    orig = backends.run_local
    with result_times() as stamps:
        register_many(pairs, str(tmp_path / "o"), workers=1, progress=False, **OPTS)
    assert len(stamps) == 3 and stamps == sorted(stamps) and backends.run_local is orig


# ------------------------------------------------------------------ a worker dies
@pytest.mark.slow  # ~80 s on a loaded 2-core machine: a worker process is restarted (torch import)
def test_dask_worker_killed_mid_run(pairs, reference, tmp_path):
    pytest.importorskip("distributed")
    rows = read_manifest(pairs) * 1
    rows = [dict(r, id=f"{r['id']}_{k}") for k in range(3) for r in rows]  # 9 pairs
    out = str(tmp_path / "out")
    client = connect("local", 2)  # the cluster of --scheduler local: its nanny restarts the killed worker
    with client.cluster, client:
        client.wait_for_workers(2)
        pids = sorted(client.run(os.getpid).values())
        killed = []

        def killer():
            t0 = time.time()
            while time.time() - t0 < 120:
                names = os.listdir(out) if os.path.isdir(out) else []
                started = [n for n in names if ".tmp-" in n or n.startswith("p0")]
                if started:  # the first pair is being written: both workers are busy
                    os.kill(pids[0], 9)
                    killed.append(pids[0])
                    return
                time.sleep(0.05)

        th = threading.Thread(target=killer)
        th.start()
        s = register_many(rows, out, client=client, progress=False, **OPTS)
        th.join()
    assert killed, "no worker was killed"
    assert s.counts == {"ok": 9}
    ref = {r["id"]: r for r in reference.records}
    _same(s.records, [dict(ref[r["id"].rsplit("_", 1)[0]], id=r["id"]) for r in s.records])


# ------------------------------------------------------------------ bad input
def _manifest(tmp_path, text):
    p = tmp_path / "m.csv"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("text, match", [
    ("id,fixed\np,a.png\n", r"missing column\(s\) \['moving'\]"),
    ("id,fixed,moving,extra\np,a.png,a.png,x\n", r"unknown column\(s\) \['extra'\]"),
    ("id,fixed,moving\np,a.png,a.png\np,a.png,a.png\n", r"row 3: duplicate id 'p' \(first on row 2\)"),
    ("id,fixed,moving\n../p,a.png,a.png\n", r"row 2: id '../p' is not a safe folder name"),
    ("id,fixed,moving\np,a.png,missing.png\n", r"row 2 \(id 'p'\): moving 'missing.png': no such file"),
    ("id,fixed,moving\np,,a.png\n", r"row 2 \(id 'p'\): column 'fixed' is empty"),
    ("id,fixed,moving\n", "no pairs"),
])
def test_bad_manifest(tmp_path, text, match):
    (tmp_path / "a.png").write_bytes(b"")
    with pytest.raises(ValueError, match=match):
        register_many(_manifest(tmp_path, text), str(tmp_path / "out"), progress=False)
    assert not (tmp_path / "out").exists()  # nothing was written


def test_unsupported_column(tmp_path, monkeypatch):
    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "lm.csv").write_text("fixed_x,fixed_y,moving_x,moving_y\n1,1,1,1\n")
    monkeypatch.setattr(manifest_mod, "register_arguments", lambda: ("fixed", "moving", "mask"))
    with pytest.raises(ValueError, match=r"row 2 \(id 'p'\): column 'landmarks' needs a torchppm.register"):
        read_manifest(_manifest(tmp_path, "id,fixed,moving,landmarks\np,a.png,a.png,lm.csv\n"))
    rows = read_manifest(_manifest(tmp_path, "id,fixed,moving,fixed_mask\np,a.png,a.png,a.png\n"))
    assert rows[0]["fixed_mask"].endswith("a.png")  # passed as the older mask= argument


def test_bad_arguments(pairs, tmp_path):
    with pytest.raises(TypeError, match="register_options"):
        register_many(pairs, str(tmp_path / "o"), progress=False, no_such_option=1)
    with pytest.raises(TypeError, match="pairs"):
        register_many(42, str(tmp_path / "o"), progress=False)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        register_many(pairs, str(f), progress=False)


def test_lock(pairs, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{os.getpid()} {os.uname().nodename}\n")  # a live run
    with pytest.raises(RuntimeError, match="output folder in use"):
        register_many(pairs, str(out), progress=False, **OPTS)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_NAME).write_text(f"{dead.pid} {os.uname().nodename}\n")  # stale: taken over
    s = register_many(read_manifest(pairs)[:1], str(out), workers=1, progress=False, **OPTS)
    assert s.counts == {"ok": 1} and not (out / LOCK_NAME).exists()


# ------------------------------------------------------------------ CLI
def test_cli(pairs, reference, tmp_path, capsys):
    out = str(tmp_path / "out")
    assert main(["batch", pairs, "--out", out, "--workers", "1", *CLI_OPTS]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("3 pairs: 3 ok, 0 skipped, 0 failed")
    with open(os.path.join(out, "summary.jsonl")) as fh:
        _same([json.loads(x) for x in fh], reference.records)
    assert main(["batch", pairs, "--out", out, "--workers", "1", *CLI_OPTS]) == 0
    assert "3 skipped" in capsys.readouterr().out
    # a failing pair: exit status 1
    bad = tmp_path / "bad.csv"
    base = os.path.dirname(pairs)
    (tmp_path / "flat.png").write_bytes(open(os.path.join(base, "p000_fixed.png"), "rb").read())
    from torchppm.images import write_image
    write_image(str(tmp_path / "flat.png"), torch.zeros(1, 48, 48))
    bad.write_text(f"id,fixed,moving\nx,flat.png,{os.path.join(base, 'p000_moving.png')}\n")
    assert main(["batch", str(bad), "--out", str(tmp_path / "o2"), "--workers", "1", *CLI_OPTS]) == 1
    assert "1 failed" in capsys.readouterr().out


def test_cli_user_errors(pairs, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["batch", pairs, "--out", str(f), *CLI_OPTS]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a folder" in err
    assert main(["batch", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o"), *CLI_OPTS]) == 2
    assert "no such file" in capsys.readouterr().err
    out = tmp_path / "locked"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{os.getpid()} {os.uname().nodename}\n")
    assert main(["batch", pairs, "--out", str(out), *CLI_OPTS]) == 2
    assert "output folder in use" in capsys.readouterr().err


def test_cli_scheduler_does_not_answer(pairs, tmp_path, capsys):
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    rc = main(["batch", pairs, "--out", str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}",
               "--timeout", "2", *CLI_OPTS])
    assert rc == 2 and time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert "no Dask scheduler answers" in err and err.strip().count("\n") == 0
    assert not (tmp_path / "o").exists()


def test_cli_scheduler_local_quiet_prints_only_the_summary(pairs, tmp_path):
    # Dask's own loggers are at INFO; the CLI's handler keeps to WARNING (no -v), so a
    # --scheduler local run prints the summary line and no cluster start-up/shut-down log
    pytest.importorskip("distributed")
    out = tmp_path / "o"
    proc = subprocess.run([sys.executable, "-m", "torchppm.cli", "batch", pairs, "--out", str(out),
                           "--scheduler", "local", "--workers", "1", *CLI_OPTS],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().startswith("3 pairs: 3 ok") and proc.stdout.strip().count("\n") == 0
    assert "INFO" not in proc.stderr and "INFO" not in proc.stdout


def test_missing_distributed(monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "distributed":
            raise ImportError("No module named 'distributed'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r"torchppm\[distributed\]"):
        backends.import_distributed()


# ------------------------------------------------------------------ tiled certification
def _map(shape, grid, amp, seed=1, mask=None):
    dom = Domain.from_shape(*shape) if mask is None else Domain.from_mask(mask)
    b = BSplineBasis(dom, grid)
    return PlanarMap(b, amp * torch.randn(b.n, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))


@pytest.mark.parametrize("kind, amp, tiles", [("iso", 0.01, (3, 5)), ("conf", 0.004, (2, 2)),
                                              ("iso", 0.05, (7, 4)), ("iso", 0.3, (2, 3))])
def test_certify_tiled_equals_certify(kind, amp, tiles):
    m = _map((64, 80), 9, amp)
    c = certify(m, K=2.0, kind=kind)
    t = certify_tiled(m, 2.0, tiles=tiles, kind=kind)
    # the same points and bounds; the numbers to the last bits of float64 (a tile's Jacobians are
    # products of other shapes, whose BLAS blocking may round differently on another CPU)
    same = lambda a, b: a == b if a is None or b is None else a == pytest.approx(b, rel=1e-12, abs=1e-300)  # noqa: E731
    assert same(t.k_max, c.k_max) and t.certified == c.certified and t.reason == c.reason
    assert (t.locally_injective, t.globally_injective) == (c.locally_injective, c.globally_injective)
    assert same(t.min_det_on_points, c.min_det_on_points) and t.points_evaluated == c.points_evaluated
    assert same(t.max_distortion_on_points, c.max_distortion_on_points) and same(t.sigma_lower, c.sigma_lower)
    if amp == 0.3:  # a folded map: not certified, the fold found in the tiles
        assert not c.certified and c.globally_injective is False


def test_certify_tiled_masked_domain_and_paper_method():
    yy, xx = torch.meshgrid(torch.arange(40.0), torch.arange(48.0), indexing="ij")
    mask = ((xx - 24) ** 2 / 22 ** 2 + (yy - 20) ** 2 / 18 ** 2) <= 1
    m = _map((40, 48), 7, 0.01, mask=mask)
    for method in ("local", "paper"):
        c = certify(m, K=2.0, method=method, h=0.02)
        t = certify_tiled(m, 2.0, tiles=(3, 3), method=method, h=0.02)
        assert (t.k_max, t.certified, t.points_evaluated) == (c.k_max, c.certified, c.points_evaluated)


def test_certify_tiled_on_cluster(cluster):
    m = _map((64, 64), 8, 0.01)
    c = certify(m, K=2.0)
    t = certify_tiled(m, 2.0, tiles=(2, 2), client=cluster)
    assert (t.k_max, t.globally_injective) == (c.k_max, c.globally_injective)


def test_certify_tiled_on_pool():
    m = _map((64, 64), 8, 0.01)
    assert certify_tiled(m, 2.0, tiles=(2, 1), workers=2).k_max == certify(m, K=2.0).k_max


def test_certify_tiled_arguments():
    m = _map((16, 16), 5, 0.0)
    with pytest.raises(TypeError, match="tiles"):
        certify_tiled(m, 2.0, tiles="2")
    with pytest.raises(ValueError, match="tiles"):
        certify_tiled(m, 2.0, tiles=(0, 2))
    with pytest.raises(TypeError, match="pmap"):
        certify_tiled("map", 2.0)


def test_label_png_masks_in_a_manifest(pairs, tmp_path):
    """A 0 / 1 label PNG (1 is 1/255 once read) in the fixed_mask column selects its pixels, as the
    CLI's --fixed-mask does (torchppm.images.read_mask), and the pair's result is register's with it."""
    from torchppm import register
    from torchppm.images import read_image

    lab = np.zeros((48, 48), np.uint8)
    lab[4:44, 4:40] = 1
    io.imsave(tmp_path / "m.png", lab, check_contrast=False)
    base = os.path.dirname(pairs)
    rows = [{"id": "p", "fixed": os.path.join(base, "p000_fixed.png"), "moving": os.path.join(base, "p000_moving.png"),
             "fixed_mask": str(tmp_path / "m.png")}]
    res = register_many(rows, str(tmp_path / "o"), workers=1, progress=False, **OPTS)
    assert res.counts == {"ok": 1}, res.records
    ref = register(read_image(rows[0]["fixed"]), read_image(rows[0]["moving"]),
                   fixed_mask=torch.as_tensor(lab > 0, dtype=torch.float64), **OPTS)
    got = np.load(tmp_path / "o" / "p" / "displacement.npy")
    assert np.abs(got - ref.displacement[0].numpy()).max() < 1e-4
