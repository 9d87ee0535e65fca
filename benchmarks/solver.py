"""Time per interactive step of the cone program (paper eq. 18): direct Clarabel vs cvxpy.

For each basis size ``n`` and active-set size ``m`` the script simulates ``--steps`` steps of
handle dragging (Algorithm 1 with a fixed active set): the targets move a little each step
and the frames are updated from the previous solution (eq. 27). Every step is solved

* by the direct path, :meth:`torchppm.socp.DistortionSOCP.solve` (assembly with vectorised
  sparse operations, Clarabel data update when the structure is unchanged), and
* by rebuilding the same problem in cvxpy each step, :meth:`DistortionSOCP.reference`
  (canonicalisation + Clarabel through cvxpy),

in the same run, so ``speedup`` is a ratio measured under the same machine load (wall time,
and process CPU time, which is insensitive to other processes on a shared machine). One JSON
line per configuration on stdout (``median`` over the warm steps; ``direct_cold_ms`` is the
first step, which also pays Clarabel's symbolic KKT setup)::

    .venv/bin/python benchmarks/solver.py --quick
    .venv/bin/python benchmarks/solver.py --jsonl benchmarks/results/solver.jsonl --table out.md

A second record type, ``"projection"``, times the projection problem of
:class:`torchppm.projection.Projector` (proximity objective only, 256 bases and 400 active points
of a 40 x 40 collocation grid; the quick run adds nothing else, the full run also 1024 / 1600)
for random maps of a few amplitudes (few to many points at the bound): the default
working-set solver (:class:`torchppm.socp.ReducedProjection`) and the ADMM solver
(:class:`torchppm.socp.ProjectionADMM`, cold starts) next to Clarabel on the whole active set
and the cvxpy model, in the same run (median ms over repeats; objective relative differences;
map differences on a 40 x 40 grid, absolute and relative to the displacement). A third record,
``"projection_batch"``, projects 8 maps (random point subsets and perturbations) with one
batched ADMM call and with 8 single calls.

``--projection-only`` skips the interactive-step records; ``--threads`` (default 1) limits torch
and the BLAS threads; ``--device cuda`` runs the ADMM solver of the projection records there (the
batch record's times are then wall times after synchronising, else process CPU times).

The constrained points are a random subset (seeded) of a dense collocation grid; the problem
is iso, ``K = 2``, ARAP + biharmonic regulariser, four soft handles (eq. 30) stretching the
domain beyond ``K`` so that constraints are active.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import statistics
import sys
import time
from typing import Any, Dict, List, Optional

import torch

from torchppm import BSplineBasis, Domain
from torchppm.collocation import normalized_frames
from torchppm.socp import DistortionSOCP, InfeasibleError, ProjectionADMM, Prox, ReducedProjection

if __package__:  # imported as benchmarks.solver
    from ._device import check_device, synchronize
else:  # run as a script: benchmarks/ is the first entry of sys.path
    from _device import check_device, synchronize

log = logging.getLogger("benchmarks.solver")

BSPLINE_GRIDS = {36: 6, 64: 8, 144: 12, 256: 16, 1024: 32}
GAUSS_GRIDS = {36: 6, 64: 8, 144: 12, 256: 16}
ACTIVE = (20, 50, 100, 200, 400, 800)


def make_basis(kind: str, n: int, dom: Domain):
    if kind == "bspline":
        g = BSPLINE_GRIDS[n]
        return BSplineBasis(dom, (g, g))
    from torchppm.bases.gaussian import GaussianBasis  # written by another engineer
    g = GAUSS_GRIDS[n]
    return GaussianBasis(dom, grid=(g, g))


def handles(step: int):
    src = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.5, 0.75], [0.3, 0.6]], dtype=torch.float64)
    t = 0.02 * step
    dst = torch.tensor([[0.05 - t, 0.22], [0.95 + t, 0.28], [0.52, 0.85 + t], [0.3, 0.6]], dtype=torch.float64)
    return src, dst


def run_config(kind: str, n: int, m: int, steps: int, cvxpy_steps: int, dom: Domain, Zall: torch.Tensor,
               seed: int = 0) -> Dict[str, Any]:
    basis = make_basis(kind, n, dom)
    t0 = time.perf_counter()
    sc = DistortionSOCP(basis, kind="iso", K=2.0, energy="arap+biharmonic", lam=1e-2)
    build_s = time.perf_counter() - t0
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(Zall.shape[0], generator=g)[:m]
    Zp = sc.prepare(Zall)  # the whole collocation grid, once (Algorithm 1: precompute)
    pts = Zp.subset(idx)
    frames = torch.zeros(m, 2, dtype=torch.float64)
    frames[:, 0] = 1.0
    direct_ms: List[float] = []
    direct_cpu: List[float] = []
    ref_cpu: List[float] = []
    solve_ms: List[float] = []
    setup_ms: List[float] = []
    iters: List[int] = []
    statuses: List[str] = []
    ref_ms: List[float] = []
    rel_obj: List[float] = []
    f_diff: List[float] = []
    G = dom.grid(12, 12)
    from torchppm.mapping import evaluate

    def fvals(theta):
        v, _ = evaluate(basis, theta[None, :basis.n], theta[None, basis.n:].transpose(1, 2), G, jacobian=False)
        return v[0]

    for k in range(steps):
        src, dst = handles(k)
        t, tc = time.perf_counter(), time.process_time()
        res = sc.solve(pts, frames, src, dst)
        direct_ms.append(1e3 * (time.perf_counter() - t))
        direct_cpu.append(1e3 * (time.process_time() - tc))
        solve_ms.append(1e3 * res.seconds)
        setup_ms.append(1e3 * res.setup_seconds)
        iters.append(res.iterations)
        statuses.append(res.status)
        if k < cvxpy_steps:
            t, tc = time.perf_counter(), time.process_time()
            try:
                ref = sc.reference(pts, frames, src, dst)
                ref_ms.append(1e3 * (time.perf_counter() - t))
                ref_cpu.append(1e3 * (time.process_time() - tc))
                if res.ok and ref.ok:
                    rel_obj.append(abs(res.objective - ref.objective) / max(1e-12, abs(ref.objective)))
                    f_diff.append(float((fvals(res.theta) - fvals(ref.theta)).abs().max()))
            except InfeasibleError:  # pragma: no cover - soft handles are always feasible
                ref_ms.append(float("nan"))
        if res.ok:  # eq. (27) frames for the next step
            JS, _ = sc.similarity(res.theta, pts)
            frames = normalized_frames(JS)
    warm = direct_ms[1:] if len(direct_ms) > 1 else direct_ms
    med = statistics.median(warm)
    ref_med = statistics.median(ref_ms) if ref_ms else float("nan")
    # compare like with like: cvxpy steps against the direct steps they were run beside
    direct_same = statistics.median(direct_ms[:len(ref_ms)]) if ref_ms else float("nan")
    out = {
        "bench": "socp_step",
        "basis": kind,
        "n": n,
        "m": m,
        "steps": steps,
        "direct_ms_median": round(med, 2),
        "direct_cpu_ms_median": round(statistics.median(direct_cpu[1:] or direct_cpu), 2),
        "direct_cold_ms": round(direct_ms[0], 2),
        "direct_clarabel_solve_ms_median": round(statistics.median(solve_ms[1:] or solve_ms), 2),
        "direct_setup_ms_median": round(statistics.median(setup_ms[1:] or setup_ms), 2),
        "iterations_median": statistics.median(iters),
        "statuses": sorted(set(statuses)),
        "cvxpy_steps": len(ref_ms),
        "cvxpy_ms_median": round(ref_med, 2),
        "cvxpy_cpu_ms_median": round(statistics.median(ref_cpu), 2) if ref_cpu else None,
        "speedup_vs_cvxpy": round(ref_med / direct_same, 2) if ref_ms else None,
        "speedup_vs_cvxpy_cpu": round(statistics.median(ref_cpu) / statistics.median(direct_cpu[:len(ref_cpu)]), 2)
        if ref_cpu else None,
        "objective_rel_diff_max": max(rel_obj) if rel_obj else None,
        "map_abs_diff_max": max(f_diff) if f_diff else None,
        "socp_build_s": round(build_s, 3),
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }
    return out


def projection_config(n: int, m: int, amp: float, repeats: int, seed: int = 0, device: str = "cpu") -> Dict[str, Any]:
    """One ``"projection"`` record: reduced vs Clarabel (whole active set) vs cvxpy; the ADMM
    solver on ``device`` (the others on the CPU)."""
    from torchppm import Projector
    from torchppm.mapping import evaluate

    dom = Domain.from_shape(257, 257)
    g_ = BSPLINE_GRIDS[n]
    basis = BSplineBasis(dom, (g_, g_))
    proj = Projector(basis, K=2.0, collocation=int(round(math.sqrt(max(m, 4) * 4))), solver="clarabel")
    g = torch.Generator().manual_seed(seed)
    th = proj.identity()
    th[: basis.n] += amp * torch.randn(basis.n, 2, generator=g, dtype=torch.float64)
    idx = torch.randperm(proj.colloc.num_points, generator=g)[:m].sort().values
    pts = proj._prepared.subset(idx)
    JS, _ = proj.socp.similarity(th, pts)
    frames = normalized_frames(JS)
    prox = Prox(th, proj.gram, 1.0)
    rp = ReducedProjection(proj.socp, proj.gram)
    G = dom.grid(40, 40)

    def fv(t: torch.Tensor) -> torch.Tensor:
        return evaluate(basis, t[None, :basis.n], t[None, basis.n:].transpose(1, 2).contiguous(), G,
                        jacobian=False)[0][0]

    def timed(fn):
        ms, cpu, res = [], [], None
        for _ in range(repeats):
            t, tc = time.perf_counter(), time.process_time()
            res = fn()
            synchronize(device)
            ms.append(1e3 * (time.perf_counter() - t))
            cpu.append(1e3 * (time.process_time() - tc))
        return res, statistics.median(ms), statistics.median(cpu)

    adm = ProjectionADMM(proj.socp.param, proj.gram, proj.kind, proj.socp.K, proj.delta, device=device)
    r, r_ms, r_cpu = timed(lambda: rp.solve(pts, frames, th))
    adm.solve([pts], [frames], [th])   # the device's kernels and allocations: not timed
    a, a_ms, a_cpu = timed(lambda: adm.solve([pts], [frames], [th])[0])
    c, c_ms, c_cpu = timed(lambda: proj.socp.solve(pts, frames, prox=prox))
    t, tc = time.perf_counter(), time.process_time()
    ref = proj.socp.reference(pts, frames, prox=prox)
    ref_ms, ref_cpu = 1e3 * (time.perf_counter() - t), 1e3 * (time.process_time() - tc)
    out: Dict[str, Any] = {"bench": "projection", "basis": "bspline", "n": n, "m": m, "amplitude": amp,
                           "admm_device": str(device),
                           "repeats": repeats, "reduced_ms_median": round(r_ms, 2),
                           "reduced_cpu_ms_median": round(r_cpu, 2), "admm_ms_median": round(a_ms, 2),
                           "admm_cpu_ms_median": round(a_cpu, 2), "admm_iterations": a.iterations,
                           "admm_polished": a.polished,
                           "clarabel_ms_median": round(c_ms, 2),
                           "clarabel_cpu_ms_median": round(c_cpu, 2), "cvxpy_ms": round(ref_ms, 1),
                           "cvxpy_cpu_ms": round(ref_cpu, 1), "speedup_vs_clarabel_cpu": round(c_cpu / r_cpu, 1),
                           "admm_speedup_vs_clarabel_cpu": round(c_cpu / a_cpu, 1),
                           "status": [r.status, a.status, c.status, ref.status], "ok": [r.ok, a.ok, c.ok, ref.ok],
                           "rounds": r.info.get("rounds"), "working_set": r.info.get("working_set"),
                           "eliminated": r.info.get("rank", 0) > 0, "violation": r.violation,
                           "admm_violation": a.violation}
    if r.ok and c.ok:
        fr, fc = fv(r.theta), fv(c.theta)
        disp = float((fc - G).abs().max())
        out.update(objective=[r.objective, c.objective, ref.objective if ref.ok else None],
                   objective_rel_diff_vs_clarabel=(r.objective - c.objective) / max(1e-300, abs(c.objective)),
                   map_abs_diff_vs_clarabel=float((fr - fc).abs().max()), displacement_max=disp,
                   map_rel_diff_vs_clarabel=float((fr - fc).abs().max()) / max(disp, 1e-300))
        if ref.ok:
            out.update(map_abs_diff_vs_cvxpy=float((fr - fv(ref.theta)).abs().max()),
                       clarabel_map_abs_diff_vs_cvxpy=float((fc - fv(ref.theta)).abs().max()))
    if a.ok and c.ok:
        fa, fc = fv(a.theta.cpu()), fv(c.theta)
        out.update(admm_objective=a.objective,
                   admm_objective_rel_diff_vs_clarabel=(a.objective - c.objective) / max(1e-300, abs(c.objective)),
                   admm_map_abs_diff_vs_clarabel=float((fa - fc).abs().max()))
        if ref.ok:
            out.update(admm_map_abs_diff_vs_cvxpy=float((fa - fv(ref.theta)).abs().max()))
    out["loadavg_1min"] = round(os.getloadavg()[0], 2)
    return out


def batch_config(n: int, m: int, amp: float, B: int, repeats: int, seed: int = 0,
                 device: str = "cpu") -> Dict[str, Any]:
    """One ``"projection_batch"`` record: ``B`` maps by one batched ADMM call and by ``B`` single
    calls, on ``device`` (the ratios are of process CPU time on the CPU, of wall time on a GPU)."""
    from torchppm import Projector

    dom = Domain.from_shape(257, 257)
    g_ = BSPLINE_GRIDS[n]
    basis = BSplineBasis(dom, (g_, g_))
    proj = Projector(basis, K=2.0, collocation=int(round(math.sqrt(max(m, 4) * 4))), solver="clarabel")
    g = torch.Generator().manual_seed(seed)
    P, Fr, Th = [], [], []
    for _ in range(B):
        th = proj.identity()
        th[: basis.n] += amp * torch.randn(basis.n, 2, generator=g, dtype=torch.float64)
        idx = torch.randperm(proj.colloc.num_points, generator=g)[:m].sort().values
        pts = proj._prepared.subset(idx)
        P.append(pts)
        Fr.append(normalized_frames(proj.socp.similarity(th, pts)[0]))
        Th.append(th)
    adm = ProjectionADMM(proj.socp.param, proj.gram, proj.kind, proj.socp.K, proj.delta, device=device)
    gpu = torch.device(device).type != "cpu"
    clock = time.perf_counter if gpu else time.process_time
    ms = "_ms" if gpu else "_cpu_ms"   # the records' keys name their clock
    adm.solve(P[:1], Fr[:1], Th[:1])   # the device's kernels and allocations: not timed

    def cpu(fn):
        ts, res = [], None
        for _ in range(repeats):
            t = clock()
            res = fn()
            synchronize(device)
            ts.append(1e3 * (clock() - t))
        return res, statistics.median(ts)

    batch, b_cpu = cpu(lambda: adm.solve(P, Fr, Th))
    singles, one_cpu = [], []
    for b in range(B):
        r, c = cpu(lambda: adm.solve([P[b]], [Fr[b]], [Th[b]])[0])
        singles.append(r)
        one_cpu.append(c)
    diff = max(float((a.theta - s_.theta).abs().max()) for a, s_ in zip(batch, singles))
    return {"bench": "projection_batch", "basis": "bspline", "n": n, "m": m, "amplitude": amp, "B": B,
            "repeats": repeats, "device": str(device), "clock": "wall" if gpu else "process CPU",
            f"batch{ms}_median": round(b_cpu, 2), f"single{ms}_median": round(statistics.median(one_cpu), 2),
            f"singles{ms}_sum": round(sum(one_cpu), 2),
            "batch_over_one": round(b_cpu / statistics.median(one_cpu), 2),
            "batch_over_sum": round(b_cpu / sum(one_cpu), 2),
            "iterations": [r.iterations for r in batch], "ok": [r.ok for r in batch],
            "theta_max_diff_batch_vs_single": diff, "loadavg_1min": round(os.getloadavg()[0], 2)}


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few configurations and steps (about a minute)")
    ap.add_argument("--steps", type=int, default=None, help="steps per configuration")
    ap.add_argument("--cvxpy-steps", type=int, default=None, help="steps also solved by the cvxpy rebuild")
    ap.add_argument("--jsonl", default=None, help="also append the JSON lines to this file")
    ap.add_argument("--table", default=None, help="write a markdown table here")
    ap.add_argument("--no-gaussian", action="store_true")
    ap.add_argument("--projection-only", action="store_true", help="only the projection records")
    ap.add_argument("--threads", type=int, default=1, help="torch and BLAS threads (default 1)")
    ap.add_argument("--device", default="cpu",
                    help="the ADMM projection's device, e.g. cuda (the projection records; default cpu)")
    args = ap.parse_args(argv)
    dev = check_device(ap, args.device)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(max(1, args.threads))
    try:  # scipy's LAPACK (band Cholesky of the ADMM x-update) threads as well
        from threadpoolctl import threadpool_limits
        threadpool_limits(max(1, args.threads))
    except ImportError:  # pragma: no cover
        pass
    if args.quick:
        configs = [("bspline", n, m) for n in (36, 256) for m in (20, 100, 400)] + [("gaussian", 64, 100)]
        steps, cv_steps = args.steps or 4, args.cvxpy_steps or 3
    else:
        configs = [("bspline", n, m) for n in BSPLINE_GRIDS for m in ACTIVE]
        configs += [("gaussian", n, m) for n in GAUSS_GRIDS for m in ACTIVE]
        steps, cv_steps = args.steps or 8, args.cvxpy_steps or 5
    if args.no_gaussian:
        configs = [c for c in configs if c[0] != "gaussian"]
    dom = Domain.from_shape(257, 257)
    Zall = dom.collocation_grid(n=40).points  # 1600 collocation points
    header = {"bench": "socp_step_env", "python": platform.python_version(), "torch": torch.__version__,
              "cpus": os.cpu_count(), "machine": platform.machine(), "quick": bool(args.quick),
              "threads": args.threads, "device": args.device}
    if dev.type == "cuda":
        header["gpu"] = torch.cuda.get_device_name(dev)
    try:
        import clarabel
        import cvxpy
        header.update(clarabel=clarabel.__version__, cvxpy=cvxpy.__version__)
    except Exception:  # pragma: no cover
        pass
    lines = [header]
    print(json.dumps(header), flush=True)
    proj_configs = [(256, 400, a) for a in (0.02, 0.03, 0.04, 0.06)]
    if not args.quick:
        proj_configs += [(1024, 1600, a) for a in (0.01, 0.02)]
    for n, m, amp in proj_configs:
        rec = projection_config(n, m, amp, 3 if args.quick else 5, device=args.device)
        lines.append(rec)
        print(json.dumps(rec), flush=True)
    rec = batch_config(256, 400, 0.04, 8, 3 if args.quick else 5, device=args.device)
    lines.append(rec)
    print(json.dumps(rec), flush=True)
    if args.projection_only:
        configs = []
    for kind, n, m in configs:
        try:
            rec = run_config(kind, n, m, steps, cv_steps, dom, Zall)
        except ImportError as exc:
            rec = {"bench": "socp_step", "basis": kind, "n": n, "m": m, "skipped": str(exc)}
        lines.append(rec)
        print(json.dumps(rec), flush=True)
    if args.jsonl:
        with open(args.jsonl, "a") as fh:
            for rec in lines:
                fh.write(json.dumps(rec) + "\n")
    if args.table:
        rows = ["| basis | n | m | direct ms (median) | direct CPU ms | cold ms | Clarabel ms | iters | cvxpy ms | "
                "speedup (wall) | speedup (CPU) |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in lines[1:]:
            if "skipped" in r or r.get("bench") != "socp_step":
                continue
            rows.append(f"| {r['basis']} | {r['n']} | {r['m']} | {r['direct_ms_median']} | "
                        f"{r['direct_cpu_ms_median']} | "
                        f"{r['direct_cold_ms']} | {r['direct_clarabel_solve_ms_median']} | {r['iterations_median']} | "
                        f"{r['cvxpy_ms_median']} | {r['speedup_vs_cvxpy']} | {r['speedup_vs_cvxpy_cpu']} |")
        with open(args.table, "w") as fh:
            fh.write("\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
