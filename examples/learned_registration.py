"""Learned registration with certified B-spline warps (CPU, a few minutes).

A tiny CNN sees a (fixed, moving) pair and predicts the coefficients of a cubic B-spline map
on an 8x8 control grid; the moving image is warped by :class:`torchppm.WarpLayer` and compared
with the fixed one. Pairs are synthetic: the bundled images in ``data/`` (downsampled) warped by
random smooth B-spline maps (up to ``--amp`` model units), so the true field is known. The
default targets (amp 0.25, about 8 px) exceed the default bound ``K = 1.25`` (iso), so the
predictions that learn them need the projection.

Two ways to certify the prediction (distortion ``<= K (1 - margin)`` on a 24x24 collocation
grid, then proven ``<= K`` on the whole domain by :func:`torchppm.certificate.certify_adaptive`):

* ``inference``: train without the constraint, project at test time only;
* ``train``: train through :class:`torchppm.CertifiedProjection` (implicit KKT gradient).

Writes one JSON line per mode with the test end-point error (pixels) of the raw and the
projected predictions (and of the projected true maps: the best a certified prediction can
do), folding pixels (``det J <= 0``), per set of maps (``true``, ``true_projected``, ``raw``,
``projected``) the fraction violating ``K``, the fraction certified, ``k_max`` and the fraction
with folds, the fraction of training predictions the projection moved, and the time per
training batch.

    python examples/learned_registration.py            # full run (400 iterations)
    python examples/learned_registration.py --smoke    # 2 iterations, 32x32 (the test suite runs it)
"""
from __future__ import annotations

import argparse
import glob
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import torchppm
from torchppm import BSplineBasis, CertifiedProjection, Domain, PlanarMap, WarpLayer
from torchppm._json import dumps
from torchppm.certificate import certify_adaptive
from torchppm.images import read_image

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_images(size: int) -> torch.Tensor:
    """``(N, 1, size, size)`` float32 grey images from ``data/*/fixed.png``."""
    paths = sorted(glob.glob(os.path.join(ROOT, "data", "*", "fixed.png")))
    imgs = [read_image(p)[:1] for p in paths]
    return F.interpolate(torch.stack(imgs), size=(size, size), mode="area")


def random_coeffs(n: int, grid: int, amp: float, g: torch.Generator) -> torch.Tensor:
    """``(n, grid^2, 2)`` smooth random coefficients (model units)."""
    c = torch.randn(n, 2, grid, grid, generator=g)
    c = F.avg_pool2d(F.pad(c, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    c = c / c.abs().amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6) * amp
    return c.permute(0, 2, 3, 1).reshape(n, grid * grid, 2)


def make_pairs(images, layer, n, amp, g):
    """``(inputs (n, 2, H, W), fixed (n, 1, H, W), moving, true field (n, H, W, 2), true coeffs)``."""
    idx = torch.randint(0, images.shape[0], (n,), generator=g)
    moving = images[idx]
    c = random_coeffs(n, layer.basis.grid[0], amp, g)
    with torch.no_grad():
        fixed, field = layer(moving, c)  # fixed(x) = moving(f(x))
    return torch.cat([fixed, moving], 1), fixed, moving, field, c


class Net(nn.Module):
    """Tiny CNN: (fixed, moving) -> B-spline coefficients ``(B, g*g, 2)`` in model units."""

    def __init__(self, grid: int, scale: float = 0.05) -> None:
        super().__init__()
        self.grid, self.scale = grid, scale
        self.body = nn.Sequential(
            nn.Conv2d(2, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(32, 32, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(grid),
            nn.Conv2d(32, 2, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.body(x) * self.scale  # (B, 2, g, g)
        return out.permute(0, 2, 3, 1).reshape(x.shape[0], self.grid * self.grid, 2)


def folds(basis: BSplineBasis, coeffs: torch.Tensor) -> torch.Tensor:
    """``(B,)`` number of pixels with ``det J <= 0``."""
    h, w = basis.domain.shape
    xs, ys = basis.domain.grid_axes(w, h)
    eye = torch.eye(2, 3, dtype=torch.float64).expand(coeffs.shape[0], 2, 3)
    _, J = torchppm.mapping.evaluate_grid(basis, coeffs.double(), eye, xs, ys, jacobian=True)
    return (torch.linalg.det(J) <= 0).sum(dim=(1, 2))


def epe(field: torch.Tensor, true: torch.Tensor, size: int) -> float:
    """Mean end-point error in pixels between two normalized fields."""
    return float((torch.linalg.vector_norm(field - true, dim=-1) * (size - 1) / 2).mean())


def run(mode: str, args, images, layer, proj) -> dict:
    g = torch.Generator().manual_seed(args.seed)
    torch.manual_seed(args.seed)
    net = Net(args.grid)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    times, acted = [], []
    for it in range(args.iters):
        x, fixed, moving, _, _ = make_pairs(images, layer, args.batch, args.amp, g)
        t0 = time.perf_counter()
        c = net(x)
        if mode == "train":
            out = proj(c)
            c = out.coeffs
            acted += [r.status != "skipped" for r in out.reports]
        warped, _ = layer(moving, c)
        loss = F.mse_loss(warped, fixed)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    gt = torch.Generator().manual_seed(args.seed + 1000)
    x, fixed, moving, true, c_true = make_pairs(images, layer, args.test, args.amp, gt)
    with torch.no_grad():
        c_raw = net(x)
    c_proj = proj(c_raw).coeffs.detach()
    c_true_proj = proj(c_true).coeffs.detach()  # the best a certified prediction can do
    _, f_raw = layer(moving, c_raw)
    _, f_proj = layer(moving, c_proj)
    _, f_true_proj = layer(moving, c_true_proj)
    res = {"mode": mode, "iterations": args.iters, "batch": args.batch, "K": args.K,
           "seconds_per_batch": float(np.mean(times)) if times else None,
           # fraction of training predictions the projection moved (train mode only)
           "projected_fraction_training": float(np.mean(acted)) if acted else None,
           "test_epe_px_raw": epe(f_raw, true, args.size), "test_epe_px_projected": epe(f_proj, true, args.size),
           "folding_pixels_raw": int(folds(layer.basis, c_raw).sum()),
           "folding_pixels_projected": int(folds(layer.basis, c_proj).sum()),
           "test_epe_px_true_projected": epe(f_true_proj, true, args.size)}
    for name, c in (("true", c_true), ("true_projected", c_true_proj), ("raw", c_raw), ("projected", c_proj)):
        res.update({f"{key}_{name}": v for key, v in certify_set(layer.basis, c, args.K).items()})
    return res


def certify_set(basis: BSplineBasis, coeffs: torch.Tensor, K: float) -> dict:
    """Whole-domain figures of ``B`` maps ``(B, n, 2)``.

    ``violating_fraction``: maps whose distortion exceeds ``K`` at a point of the dense grid of
    :func:`torchppm.certify` (a sure violation), ``distortion_max`` the largest such value;
    ``certified_fraction``: maps proven ``<= K`` on the whole domain by :func:`certify_adaptive`
    (tried only on the maps within ``K`` on that grid); ``k_max``: the largest proven bound
    (the fixed-grid bound for the maps not tried; ``inf`` when none is proven);
    ``folding_fraction``: maps with a pixel of ``det J <= 0``.
    """
    pm = PlanarMap(basis, coeffs.double())
    grid = torchppm.certify(pm, K=K, kind="iso", boundary=False)
    grid = grid if isinstance(grid, list) else [grid]
    within = [i for i, ct in enumerate(grid) if ct.max_distortion_on_points <= K]
    k = [ct.k_max for ct in grid]
    if within:
        certs = certify_adaptive(PlanarMap(basis, coeffs[within].double()), K, kind="iso")
        for i, ct in zip(within, certs if isinstance(certs, list) else [certs]):
            k[i] = ct.k_max
    inside = [v is not None and v <= K for v in k]
    return {"violating_fraction": 1.0 - len(within) / len(grid),
            "distortion_max": max(ct.max_distortion_on_points for ct in grid),
            "certified_fraction": float(np.mean(inside)),
            "k_max": max((v if v is not None else float("inf")) for v in k),
            "folding_fraction": float((folds(basis, coeffs) > 0).double().mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="2 iterations, tiny test set")
    ap.add_argument("--iters", type=int, default=400)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--test", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--grid", type=int, default=8)
    ap.add_argument("--amp", type=float, default=0.25, help="max coefficient of the true maps (model units)")
    ap.add_argument("--K", type=float, default=1.25)
    ap.add_argument("--margin", type=float, default=0.1, help="the projection bounds D by K (1 - margin) on its grid")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="inference,train")
    ap.add_argument("--out", default=None, help="also write the JSON lines to this file")
    args = ap.parse_args(argv)
    if args.smoke:
        args.iters, args.batch, args.test, args.size = 2, 2, 2, 32
    images = load_images(args.size)
    basis = BSplineBasis(Domain.from_shape(args.size, args.size), args.grid)
    layer = WarpLayer(basis)
    # D <= K (1 - margin) on the collocation grid leaves room for the whole-domain proof of K
    proj = CertifiedProjection(basis, K=args.K * (1.0 - args.margin), collocation=24)
    lines = []
    for mode in args.modes.split(","):
        lines.append(dumps(run(mode, args, images, layer, proj)))
        print(lines[-1], flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
