"""Random elastic augmentation: time and folds of RandomCertifiedWarp against kornia (and MONAI).

One JSON line per record, each with the machine (``cpu_count``, ``torch_threads``,
``torch_version``):

* ``{"bench": "augment_time", ...}``: a batch of ``--batch`` images ``--size x --size`` (3 channels,
  float32, CPU), every sample warped (``p=1``): median milliseconds per batch over ``--batches``
  batches after ``--warmup`` warm-up batches, for :class:`torchppm.augment.RandomCertifiedWarp`
  and ``kornia.augmentation.RandomElasticTransform(alpha=(4, 4))`` (default kernel 63 and sigma
  32), interleaved in the same run; ``time_ratio_vs_kornia`` = ours / kornia (< 1: faster).
* ``{"bench": "augment_folds", "method": ...}``: over all timed batches, pixels whose sampling
  field has ``det J <= 0`` (:func:`torchppm.qc.qc_report` on the displacement in pixels, central
  differences), samples with at least one fold, displacement and distortion statistics. kornia's
  displacement is rebuilt from its stored noise (the smoothing of
  ``kornia.geometry.transform.elastic_transform2d``) and checked against kornia's own warp of a
  coordinate image (``reconstruction_error_px``).
* MONAI ``Rand2DElastic`` (spacing 20, magnitude 1-2): folds measured by warping a coordinate
  image, if ``monai`` is importable; otherwise a ``{"bench": "augment_folds", "method": "monai",
  "skipped": ...}`` note.

Usage: ``python benchmarks/augment.py [--batches 20] [--warmup 3] [--size 128] [--batch 8]
[--max-displacement 8] [--K 2] [--threads N]``.
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings
from typing import Any, Callable, Dict, List

import torch

from torchppm._json import dumps
from torchppm.augment import RandomCertifiedWarp
from torchppm.qc import jacobian_determinant, qc_report

if __package__:  # imported as benchmarks.augment
    from ._machine import machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    from _machine import machine_info

SEED = 0


def emit(rec: Dict[str, Any]) -> None:
    rec["machine"] = machine_info()
    print(dumps(rec), flush=True)


def kornia_displacement(aug: Any, noise: torch.Tensor) -> torch.Tensor:
    """kornia's sampling displacement in pixels, ``(B, H, W, 2)`` (x, y), from its noise ``(B, 2, H, W)``.

    Same steps as ``elastic_transform2d``: separable Gaussian smoothing (zero border) scaled by
    alpha, in normalized coordinates of ``align_corners=False`` (1 unit = W/2 or H/2 pixels).
    """
    from kornia.filters import filter2d_separable
    from kornia.filters.kernels import get_gaussian_kernel1d

    f = aug.flags
    (ky, kx), (sy, sx), (ax, ay) = f["kernel_size"], f["sigma"], f["alpha"]
    assert not f["align_corners"]
    kern_x = get_gaussian_kernel1d(kx, torch.tensor([[float(sx)]], dtype=noise.dtype))
    kern_y = get_gaussian_kernel1d(ky, torch.tensor([[float(sy)]], dtype=noise.dtype))
    dx = filter2d_separable(noise[:, :1], kern_x, kern_y, border_type="constant") * ax
    dy = filter2d_separable(noise[:, 1:], kern_x, kern_y, border_type="constant") * ay
    H, W = noise.shape[-2:]
    return torch.cat([dx * (W / 2.0), dy * (H / 2.0)], 1).permute(0, 2, 3, 1)


def coordinate_image(B: int, H: int, W: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``(B, 2, H, W)``: channel 0 the pixel x, channel 1 the pixel y."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return torch.stack([xs, ys]).expand(B, 2, H, W).contiguous()


def fold_record(method: str, disp: List[torch.Tensor], extra: Dict[str, Any], mask=None) -> Dict[str, Any]:
    u = torch.cat(disp).to(torch.float64)
    rep = qc_report(u, mask)
    det = jacobian_determinant(u)
    if mask is not None:
        det = torch.where(mask, det, torch.ones_like(det))
    norms = torch.linalg.vector_norm(u, dim=-1)
    rec = {"bench": "augment_folds", "method": method, "samples": int(u.shape[0]),
           "pixels": rep.num_pixels, "folds": rep.folds,
           "samples_with_folds": int(((det <= 0).flatten(1).sum(1) > 0).sum()),
           "min_det": rep.min_det, "isometric_max": rep.isometric_max, "conformal_max": rep.conformal_max,
           "displacement_mean_px": float(norms.mean()), "displacement_max_px": float(norms.max())}
    rec.update(extra)
    return rec


def monai_record(B: int, H: int, W: int, batches: int) -> Dict[str, Any]:
    try:
        from monai.transforms import Rand2DElastic
    except Exception as exc:  # not a dependency of the project
        return {"bench": "augment_folds", "method": "monai", "skipped": f"monai not importable: {exc}"}
    t = Rand2DElastic(spacing=(20, 20), magnitude_range=(1, 2), prob=1.0, mode="bilinear",
                      padding_mode="border")
    t.set_random_state(SEED)
    coords = coordinate_image(1, H, W, torch.float32)[0]
    disp, masks = [], []
    for _ in range(batches * B):
        pos = torch.as_tensor(t(coords)).to(torch.float64)  # sampled pixel positions (2, H, W)
        base = coords.to(torch.float64)
        disp.append((pos - base).permute(1, 2, 0)[None])
        inside = (pos[0] > 0.5) & (pos[0] < W - 1.5) & (pos[1] > 0.5) & (pos[1] < H - 1.5)
        masks.append(inside[None])
    mask = torch.cat(masks)
    return fold_record("monai", disp, {"params": "Rand2DElastic(spacing=(20, 20), magnitude_range=(1, 2))",
                                       "note": "pixels sampled within 1.5 px of the border excluded"}, mask)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--max-displacement", type=float, default=8.0)
    ap.add_argument("--K", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    import kornia
    from kornia.augmentation import RandomElasticTransform

    B, H, W = args.batch, args.size, args.size
    torch.manual_seed(SEED)
    ours = RandomCertifiedWarp(grid=6, max_displacement=args.max_displacement, K=args.K, kind="iso",
                               p=1.0, generator=SEED)
    theirs = RandomElasticTransform(alpha=(4.0, 4.0), p=1.0)
    images = torch.rand(args.warmup + args.batches, B, 3, H, W, generator=torch.Generator().manual_seed(SEED))
    t_ours: List[float] = []
    t_kornia: List[float] = []
    d_ours, d_kornia, bounds, capped = [], [], [], 0
    rec_err = 0.0

    def timed(fn: Callable[[], Any]) -> float:
        t0 = time.perf_counter()
        fn()
        return (time.perf_counter() - t0) * 1e3

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # max_displacement above the never-capped value, on purpose
        for i in range(args.warmup + args.batches):
            x = images[i]
            a = timed(lambda: ours(x))
            k = timed(lambda: theirs(x))
            if i < args.warmup:
                continue
            t_ours.append(a)
            t_kornia.append(k)
            P = ours._params
            d_ours.append(ours.displacement(P, dtype=torch.float64))
            bounds.append(P["distortion_bound"])
            capped += int((P["displacement_bound"] < args.max_displacement * (1 - 1e-9)).sum())
            noise = theirs._params["noise"].to(torch.float64)
            dk = kornia_displacement(theirs, noise)
            d_kornia.append(dk)
            # cross-check with kornia's own warp of a coordinate image (interior samples)
            from kornia.geometry.transform import elastic_transform2d
            f = theirs.flags
            pos = elastic_transform2d(coordinate_image(B, H, W), noise, f["kernel_size"], f["sigma"],
                                      f["alpha"], False, "bilinear", "border").permute(0, 2, 3, 1)
            want = coordinate_image(B, H, W).permute(0, 2, 3, 1) + dk
            inside = ((want[..., 0] > 0.5) & (want[..., 0] < W - 1.5)
                      & (want[..., 1] > 0.5) & (want[..., 1] < H - 1.5))
            rec_err = max(rec_err, float((pos - want).norm(dim=-1)[inside].max()))
    mo, mk = statistics.median(t_ours), statistics.median(t_kornia)
    emit({"bench": "augment_time", "batch": B, "height": H, "width": W, "channels": 3, "device": "cpu",
          "batches": args.batches, "warmup": args.warmup,
          "torchppm_ms": mo, "kornia_ms": mk, "time_ratio_vs_kornia": mo / mk,
          "torchppm": f"RandomCertifiedWarp(grid=6, max_displacement={args.max_displacement:g}, "
                      f"K={args.K:g}, kind='iso', p=1)",
          "kornia": "RandomElasticTransform(alpha=(4, 4), kernel_size=(63, 63), sigma=(32, 32), p=1)",
          "kornia_version": kornia.__version__})
    emit(fold_record("torchppm", d_ours, {
        "distortion_bound_max": float(torch.cat(bounds).max()), "K": args.K,
        "max_displacement": args.max_displacement, "samples_capped_by_K": capped,
        "safe_displacement_px": ours.safe_displacement((H, W))}))
    emit(fold_record("kornia", d_kornia, {"alpha": 4.0, "reconstruction_error_px": rec_err}))
    emit(monai_record(B, H, W, args.batches))


if __name__ == "__main__":
    main()
