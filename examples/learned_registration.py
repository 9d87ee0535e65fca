"""Learned registration with certified B-spline warps (CPU, a few minutes).

A tiny CNN sees a (fixed, moving) pair and predicts the coefficients of a cubic B-spline map
on an 8x8 control grid; the moving image is warped by :class:`torchppm.WarpLayer` and compared
with the fixed one. Pairs are synthetic: the bundled images in ``data/`` (downsampled) warped by
random smooth B-spline maps, so the true field is known.

Two ways to certify the prediction (distortion ``<= K`` on the collocation grid, then proven on
the whole domain by :func:`torchppm.certify`):

* ``inference``: train without the constraint, project at test time only;
* ``train``: train through :class:`torchppm.CertifiedProjection` (implicit KKT gradient).

Writes one JSON line per mode with the test end-point error (pixels) with and without the
projection, folding pixels (``det J <= 0``), the certified fraction and ``k_max``, and the time
per training batch.

    python examples/learned_registration.py            # full run
    python examples/learned_registration.py --smoke    # 2 iterations (the test suite runs it)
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
    """``(inputs (n, 2, H, W), fixed (n, 1, H, W), moving, true field (n, H, W, 2))``."""
    idx = torch.randint(0, images.shape[0], (n,), generator=g)
    moving = images[idx]
    c = random_coeffs(n, layer.basis.grid[0], amp, g)
    with torch.no_grad():
        fixed, field = layer(moving, c)  # fixed(x) = moving(f(x))
    return torch.cat([fixed, moving], 1), fixed, moving, field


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
    times = []
    for it in range(args.iters):
        x, fixed, moving, _ = make_pairs(images, layer, args.batch, args.amp, g)
        t0 = time.perf_counter()
        c = net(x)
        if mode == "train":
            c = proj(c).coeffs
        warped, _ = layer(moving, c)
        loss = F.mse_loss(warped, fixed)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    gt = torch.Generator().manual_seed(args.seed + 1000)
    x, fixed, moving, true = make_pairs(images, layer, args.test, args.amp, gt)
    with torch.no_grad():
        c_raw = net(x)
    c_proj = proj(c_raw).coeffs.detach()
    _, f_raw = layer(moving, c_raw)
    _, f_proj = layer(moving, c_proj)
    res = {"mode": mode, "iterations": args.iters, "batch": args.batch, "K": args.K,
           "seconds_per_batch": float(np.mean(times)) if times else None,
           "test_epe_px_raw": epe(f_raw, true, args.size), "test_epe_px_projected": epe(f_proj, true, args.size),
           "folding_pixels_raw": int(folds(layer.basis, c_raw).sum()),
           "folding_pixels_projected": int(folds(layer.basis, c_proj).sum())}
    for name, c in (("raw", c_raw), ("projected", c_proj)):
        certs = torchppm.certify(PlanarMap(layer.basis, c.double()), K=args.K, kind="iso")
        certs = certs if isinstance(certs, list) else [certs]
        k = [ct.k_max for ct in certs]
        res[f"certified_fraction_{name}"] = float(np.mean([v is not None and v <= args.K for v in k]))
        res[f"k_max_{name}"] = max((v if v is not None else float("inf")) for v in k)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="2 iterations, tiny test set")
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--test", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--grid", type=int, default=8)
    ap.add_argument("--amp", type=float, default=0.06, help="max coefficient of the true maps (model units)")
    ap.add_argument("--K", type=float, default=2.0)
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
    proj = CertifiedProjection(basis, K=args.K, collocation=24)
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
