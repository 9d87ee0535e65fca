"""Certification benchmarks: throughput, peak memory, and the grid the paper vs local bound needs.

Prints one JSON line per measurement:

* ``{"bench": "throughput", ...}``: ``torchppm.certify`` of a non-trivial smooth map (random
  coefficients, fixed seed, small enough to be injective) on an ``n x n`` collocation grid, for
  B-spline 16x16, Gaussian 64 (8x8 lattice) and TPS 25 (5x5 lattice); seconds (best of the
  repeats), points/s and the peak resident memory added by the call (each measurement runs in a
  fresh subprocess; ``ru_maxrss`` minus the RSS just before the call).
* ``{"bench": "bar", ...}``: the paper's bar example: a 4:1 bar, 6x6 cubic B-splines, bent by
  placing the control points (the Greville abscissae of the lattice) on concentric circular arcs
  (a quarter-circle bend, the centre line keeps its length). For the same ``K_max`` it reports
  the grid resolution per (long) side that the paper bound (eq. 9) and the local bound need:
  from strategy 2 (eq. 14, closed form) and by bisection on the grid size with ``certify``.
* ``{"bench": "batch", ...}``: 8 maps of 128 x 128 (B-spline 10x10, random small coefficients,
  local method, ``K = 3``): one :func:`certify` call per map against one :func:`certify_batch`
  call (the same certificates; the loop also on one thread, the count certify_batch picks for
  such a batch), in the same run; median wall and CPU milliseconds over the
  repeats, with the machine (``cpu_count``, ``torch_threads``, ``torch_version``, load average).
* ``{"bench": "adaptive", ...}``: a B-spline 16x16 map with a localized twist (one corner): the
  points a uniform local-bound grid needs for ``K_max = 1.02 K_points`` (bisection on the grid
  size) against :func:`certify_adaptive` (refines only the knot cells that miss the target).

Usage: ``python benchmarks/certify.py [--quick] [--threads N] [--batch-only] [--device cuda]`` (``--device``:
the batch line on that device).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import resource
import subprocess
import sys
import time
from typing import Any, Callable, Dict, List, Optional

import torch

from torchppm import BSplineBasis, Domain, GaussianBasis, PlanarMap, TPSBasis
from torchppm._threads import torch_threads
from torchppm.certificate import certify, certify_adaptive, certify_batch, local_modulus, paper_modulus, strategy2

if __package__:  # imported as benchmarks.certify
    from ._device import check_device
    from ._machine import machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    from _device import check_device
    from _machine import machine_info

__all__ = ["SEED", "BASES", "one_throughput", "bent_bar", "bar_lines", "twist_map", "adaptive_line",
           "batch_line", "main"]

SEED = 1234
BASES = ("bspline", "gaussian", "tps")


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    return float("nan")  # pragma: no cover


def _build_map(basis_name: str) -> PlanarMap:
    """A smooth, injective, non-trivial map on a 1024 x 1024 image (fixed seed)."""
    dom = Domain.from_shape(1024, 1024)
    g = torch.Generator().manual_seed(SEED)
    if basis_name == "bspline":
        basis = BSplineBasis(dom, (16, 16))
        amp = 0.004
    elif basis_name == "gaussian":
        basis = GaussianBasis(dom, grid=(8, 8))
        amp = 0.004
    elif basis_name == "tps":
        basis = TPSBasis(dom, grid=(5, 5))
        amp = 0.002
    else:
        raise ValueError(f"basis_name: unknown {basis_name!r}")
    coeffs = amp * torch.randn(1, basis.n, 2, generator=g, dtype=torch.float64)
    A = torch.tensor([[1.02, 0.03, 0.0], [-0.02, 0.99, 0.0]], dtype=torch.float64)
    return PlanarMap(basis, coeffs, A)


def _h_for(n: int, extent: float = 1.0) -> float:
    """Fill distance of an ``n x n`` grid on a square of side ``extent`` (spacing / sqrt 2)."""
    return extent / (n - 1) / math.sqrt(2.0)


def one_throughput(basis_name: str, n: int, method: str, repeats: int) -> Dict[str, Any]:
    """Run in a subprocess: certify ``repeats`` times and report the best time and peak memory."""
    pmap = _build_map(basis_name)
    h = _h_for(n)
    certify(pmap, h=_h_for(33), method=method)  # warm-up (imports, kernels)
    rss0 = _rss_mb()
    best = math.inf
    cert = None
    for _ in range(repeats):
        t = time.perf_counter()
        cert = certify(pmap, h=h, method=method)
        best = min(best, time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "bench": "throughput", "basis": basis_name, "n_functions": pmap.basis.n, "grid": f"{n}x{n}",
        "grid_shape": list(cert.grid_shape), "method": cert.method, "points": cert.points_evaluated,
        "seconds": round(best, 4), "points_per_s": round(cert.points_evaluated / best),
        "peak_extra_rss_mb": round(max(0.0, peak - rss0), 1), "peak_rss_mb": round(peak, 1),
        "k_max": cert.k_max, "k_max_paper": cert.k_max_paper,
        "max_distortion_on_points": cert.max_distortion_on_points,
        "globally_injective": cert.globally_injective, "threads": torch.get_num_threads(),
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }


# ---------------------------------------------------------------------------- bar example
def bent_bar(angle: float = math.pi / 2) -> PlanarMap:
    """4:1 bar (101 x 401 px), 6x6 B-splines, control points on circular arcs of total ``angle``.

    The control point of lattice function ``(i, j)`` is its Greville abscissa ``g_ij`` (for which
    ``sum g_ij f_ij(x) = x``) mapped by the exact bend ``(x, y) -> c + (R - (y - y_c)) (sin t, -cos t)``
    with ``t = (x - x_c)/R``, ``R = length / angle``: rows of control points lie on concentric arcs.
    The non-affine coefficients are ``bend(g) - g`` (identity affine part).
    """
    dom = Domain.from_shape(101, 401)
    bs = BSplineBasis(dom, (6, 6))
    gx, gy = bs.grid
    (dx, dy), (ox, oy) = bs.spacing, bs.origin
    X = ox + (torch.arange(gx, dtype=torch.float64) + 2.0) * dx
    Y = oy + (torch.arange(gy, dtype=torch.float64) + 2.0) * dy
    yy, xx = torch.meshgrid(Y, X, indexing="ij")
    g = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)
    xm, ym = dom.extent
    R = xm / angle
    t = (g[:, 0] - 0.5 * xm) / R
    rad = R - (g[:, 1] - 0.5 * ym)
    P = torch.stack([0.5 * xm + rad * torch.sin(t), 0.5 * ym + R - rad * torch.cos(t)], -1)
    return PlanarMap(bs, P - g)


def _bisect_n(passes: Callable[[int], bool], lo: int, hi: int) -> Optional[int]:
    """Smallest ``n`` in ``[lo, hi]`` with ``passes(n)`` (assumed monotone); ``None`` if ``hi`` fails."""
    if not passes(hi):
        return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if passes(mid):
            hi = mid
        else:
            lo = mid
    return hi


def bar_lines(quick: bool) -> List[Dict[str, Any]]:
    """The ``"bar"`` lines: per modulus the strategy-2 grid and the bisected grid for
    ``K_max = 1.5 K_points`` on :func:`bent_bar`, then the paper / local ratio (``quick``: no
    bisection with the paper's modulus)."""
    pmap = bent_bar()
    dom = pmap.domain
    xm = max(dom.extent)
    ref = certify(pmap, h=_h_for(2001, xm), method="local", boundary=False)
    K0 = ref.max_distortion_on_points  # distortion on the points (fine reference grid)
    K_max = 1.5 * K0
    out = []
    needs = {}
    for method, mod in (("paper", paper_modulus(pmap.basis, pmap.coeffs)[0]),
                        ("local", local_modulus(pmap.basis, pmap.coeffs)[0])):
        s2 = strategy2(K0, K_max, mod, "iso")
        n_s2 = int(math.ceil(xm / (s2.value * math.sqrt(2.0)) - 1e-9)) + 1
        secs = time.perf_counter()

        def passes(n: int, _m: str = method) -> bool:
            c = certify(pmap, h=_h_for(n, xm), method=_m, boundary=False, max_points=10 ** 9)
            return c.k_max is not None and c.k_max <= K_max

        if method == "paper" and quick:
            n_bis = None
        else:
            n_bis = _bisect_n(passes, max(2, n_s2 // 8), n_s2)
        line = {"bench": "bar", "method": method, "domain_px": list(dom.shape), "basis": "bspline 6x6",
                "bend_deg": 90.0, "K_points": K0, "K_max": K_max, "lipschitz_sigma": mod(1.0),
                "h_strategy2": s2.value, "n_per_side_strategy2": n_s2, "n_per_side_certify": n_bis,
                "points_strategy2": n_s2 * (int(math.ceil((n_s2 - 1) * dom.extent[1] / xm - 1e-9)) + 1),
                "seconds": round(time.perf_counter() - secs, 2)}
        needs[method] = (n_s2, n_bis)
        out.append(line)
    r_s2 = needs["paper"][0] / needs["local"][0]
    r_bis = (needs["paper"][1] / needs["local"][1]) if needs["paper"][1] and needs["local"][1] else None
    out.append({"bench": "bar", "ratio_paper_over_local_per_side_strategy2": round(r_s2, 1),
                "ratio_paper_over_local_per_side_certify": None if r_bis is None else round(r_bis, 1),
                "target_ratio": 10.0})
    return out


# ---------------------------------------------------------------------------- adaptive
def twist_map() -> PlanarMap:
    """B-spline 16x16 on 1024 x 1024: small random coefficients plus a strong local twist."""
    dom = Domain.from_shape(1024, 1024)
    b = BSplineBasis(dom, (16, 16))
    g = torch.Generator().manual_seed(SEED)
    c = 0.0005 * torch.randn(16, 16, 2, generator=g, dtype=torch.float64)
    c[3:6, 3:6] += 0.012 * torch.randn(3, 3, 2, generator=g, dtype=torch.float64)
    return PlanarMap(b, c.reshape(-1, 2))


def adaptive_line() -> Dict[str, Any]:
    """The ``"adaptive"`` line: uniform grid (bisection) vs :func:`certify_adaptive` on :func:`twist_map`."""
    pmap = twist_map()
    ref = certify(pmap, h=_h_for(2001), boundary=False)
    K0 = ref.max_distortion_on_points
    K_max = 1.02 * K0

    def passes(n: int) -> bool:
        c = certify(pmap, h=_h_for(n), boundary=False, max_points=10 ** 9)
        return c.k_max is not None and c.k_max <= K_max

    t = time.perf_counter()
    n_uni = _bisect_n(passes, 16, 6000)
    t_uni = time.perf_counter() - t
    t = time.perf_counter()
    a = certify_adaptive(pmap, K_max)
    t_ad = time.perf_counter() - t
    return {"bench": "adaptive", "basis": "bspline 16x16", "K_points": K0, "K_max": K_max,
            "uniform_n_per_side": n_uni, "uniform_points": None if n_uni is None else n_uni * n_uni,
            "adaptive_points": a.points_evaluated, "adaptive_k_max": a.k_max, "adaptive_notes": list(a.notes),
            "points_ratio": None if n_uni is None else round(n_uni * n_uni / a.points_evaluated, 1),
            "adaptive_seconds": round(t_ad, 3), "uniform_bisection_seconds": round(t_uni, 2)}


# ---------------------------------------------------------------------------- batch
def batch_line(repeats: int = 7, n_maps: int = 8, size: int = 128, grid: int = 10,
               device: Optional[str] = None) -> Dict[str, Any]:
    """The ``"batch"`` line: ``n_maps`` maps certified one call each vs one :func:`certify_batch`
    (on ``device`` when given; the certificates' numbers come back to the host, so the clocks
    read after the device's work)."""
    b = BSplineBasis(Domain.from_shape(size, size), (grid, grid))
    g = torch.Generator().manual_seed(SEED)
    maps = [PlanarMap(b, 0.003 * torch.randn(b.n, 2, generator=g, dtype=torch.float64)) for _ in range(n_maps)]
    dev = {} if device is None else {"device": device}
    certify_batch(maps, K=3.0, **dev)  # warm-up
    certify(maps[0], K=3.0, **dev)
    loop_ms, loop_cpu, loop1_ms, loop1_cpu, bat_ms, bat_cpu = [], [], [], [], [], []
    same = True
    for _ in range(repeats):
        t, tc = time.perf_counter(), time.process_time()
        single = [certify(m, K=3.0, **dev) for m in maps]
        loop_ms.append(1e3 * (time.perf_counter() - t))
        loop_cpu.append(1e3 * (time.process_time() - tc))
        with torch_threads(1):  # the loop on the thread count certify_batch picks here
            t, tc = time.perf_counter(), time.process_time()
            [certify(m, K=3.0, **dev) for m in maps]
            loop1_ms.append(1e3 * (time.perf_counter() - t))
            loop1_cpu.append(1e3 * (time.process_time() - tc))
        t, tc = time.perf_counter(), time.process_time()
        batch = certify_batch(maps, K=3.0, **dev)
        bat_ms.append(1e3 * (time.perf_counter() - t))
        bat_cpu.append(1e3 * (time.process_time() - tc))
        same = same and all(a.certified == c.certified and a.grid_shape == c.grid_shape
                            and abs(a.k_max - c.k_max) <= 1e-12 for a, c in zip(single, batch))
    med = statistics.median
    return {"bench": "batch", "maps": n_maps, "image": [size, size], "basis": f"bspline {grid}x{grid}",
            "method": batch[0].method, "grid_shape": list(batch[0].grid_shape), "repeats": repeats,
            "loop_ms_median": round(med(loop_ms), 2), "loop_cpu_ms_median": round(med(loop_cpu), 2),
            "loop_1thread_ms_median": round(med(loop1_ms), 2),
            "loop_1thread_cpu_ms_median": round(med(loop1_cpu), 2),
            "batch_ms_median": round(med(bat_ms), 2), "batch_cpu_ms_median": round(med(bat_cpu), 2),
            "speedup_cpu": round(med(loop_cpu) / med(bat_cpu), 2),
            "speedup_cpu_vs_1thread_loop": round(med(loop1_cpu) / med(bat_cpu), 2), "target_batch_ms": 100.0,
            "all_certified": all(c.certified for c in batch), "same_as_loop": same, "device": device or "cpu",
            "machine": machine_info()}


# ---------------------------------------------------------------------------- driver
def main(argv: Optional[List[str]] = None) -> None:
    """Parse ``argv`` and print the JSON lines (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run (fewer grids, no paper bisection)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--batch-only", action="store_true", help="only the batch line")
    ap.add_argument("--device", default=None, help="the batch line's device, e.g. cuda (default: the CPU)")
    ap.add_argument("--one", nargs=4, metavar=("BASIS", "N", "METHOD", "REPEATS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    check_device(ap, args.device)
    if args.one:
        b, n, meth, rep = args.one
        print(json.dumps(one_throughput(b, int(n), meth, int(rep))), flush=True)
        return
    print(json.dumps(batch_line(device=args.device)), flush=True)
    if args.batch_only:
        return
    grids = (200, 1000, 6000)
    runs = []
    for b in BASES:
        for n in grids:
            if args.quick and n == 6000 and b != "bspline":
                continue
            methods = ("local", "paper") if b in ("bspline", "gaussian") else ("paper",)
            for meth in methods:
                runs.append((b, n, meth, 3 if n <= 1000 else (1 if args.quick else 2)))
    for b, n, meth, rep in runs:
        cmd = [sys.executable, os.path.abspath(__file__), "--one", b, str(n), meth, str(rep)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            print(json.dumps({"bench": "throughput", "basis": b, "grid": f"{n}x{n}", "method": meth,
                              "error": res.stderr.strip().splitlines()[-1] if res.stderr else "failed"}))
        else:
            print(res.stdout.strip().splitlines()[-1], flush=True)
    for line in bar_lines(args.quick):
        print(json.dumps(line), flush=True)
    print(json.dumps(adaptive_line()), flush=True)


if __name__ == "__main__":
    main()
