#!/usr/bin/env python
"""Generate the bundled registration test pairs of torchppm.

Run from the repository root::

    python data/make_pairs.py

Every pair ``data/<name>/`` gets

* ``fixed.png``, ``moving.png`` -- 8-bit grayscale, 256x256 (read back as
  ``uint8 / 255`` to get floats in [0, 1]);
* ``displacement.npy`` -- (H, W, 2) float32 ground truth in pixels, (x, y)
  order, ``d(x) = f(x) - x`` where ``f`` maps FIXED coordinates to MOVING
  coordinates, so that ``moving(f(x)) ~= fixed(x)`` (a backward map, what
  ``grid_sample`` wants);
* ``meta.json`` -- provenance, deformation parameters and the checks below.

Conventions: pixel centres sit at integer coordinates, ``x`` = column index,
``y`` = row index, origin at the centre of the top-left pixel, ``y`` pointing
down (so a positive rotation angle looks clockwise on screen). In normalised
``grid_sample`` coordinates this is ``align_corners=True``:
``u = 2 x / (W - 1) - 1``.

How a pair is made: each deformation is an explicit analytic smooth map
``g = f^{-1}`` (moving -> fixed). The moving image is the (quantised) source
canvas sampled at ``g(y)`` with a cubic spline (``map_coordinates``,
order 3); the canvas is the fixed image plus a margin of real image content,
so no padding is ever sampled. ``f = g^{-1}`` is then computed on the fixed
pixel grid by vectorised Newton iteration with continuation in the
deformation strength, and verified (``max |g(f(x)) - x|``). Finally the
saved PNGs are reloaded, the moving one is warped back by the saved
displacement, and the mean absolute error against the fixed one is recorded
as ``check_mae``.

Everything is deterministic (fixed seeds, no downloads: only images that
ship inside the scikit-image wheel are used).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import scipy
import skimage
from scipy import ndimage
from skimage import color, data, io

SIZE = 256  # fixed / moving images are SIZE x SIZE
MARGIN = 20  # real image content around the fixed image inside the canvas
CANVAS = SIZE + 2 * MARGIN
CHECK_BORDER = 8  # pixels excluded at the border in check_mae
OUT_DIR = Path(__file__).resolve().parent

CREDITS = {
    "camera": "skimage.data.camera(): gray-level 'camera' image. No copyright "
    "restrictions. CC0 by the photographer (Lav Varshney).",
    "brick": "skimage.data.brick(): a small section of a brick wall. Originally "
    "from CC0Textures (https://cc0textures.com/view.php?tex=Bricks25), "
    "Creative Commons CC0 License; perspective-transformed, rotated, cropped "
    "and scaled by scikit-image.",
    "chelsea": "skimage.data.chelsea(): Chelsea the cat. No copyright "
    "restrictions. CC0 by the photographer (Stefan van der Walt).",
    "astronaut": "skimage.data.astronaut(): photograph of astronaut Eileen "
    "Collins, from the NASA Great Images database (https://flic.kr/p/r9qvLn). "
    "No known copyright restrictions, released into the public domain.",
    "gravel": "skimage.data.gravel(): grayscale gravel sample. Originally from "
    "CC0Textures (https://cc0textures.com/view.php?tex=Gravel04), Creative "
    "Commons CC0 License; rescaled, cropped and converted to grayscale by "
    "scikit-image.",
    "coffee": "skimage.data.coffee(): coffee cup, courtesy of Pikolo Espresso Bar. "
    "No copyright restrictions. CC0 by the photographer (Rachel Michetti).",
    "coins": "skimage.data.coins(): Greek coins from Pompeii, from the Brooklyn "
    "Museum Collection (https://www.brooklynmuseum.org/opencollection/archives/"
    "image/51611). No known copyright restrictions.",
}


# ----------------------------------------------------------------------------
# source images
# ----------------------------------------------------------------------------
def load_canvas(name: str, margin: int = MARGIN):
    """Return (canvas float64 in [0,1] quantised to 8 bit, preprocessing text).

    The canvas is (SIZE + 2 margin) squared (CANVAS by default); the fixed image
    is its central SIZE x SIZE crop.
    """
    CANVAS = SIZE + 2 * margin
    img = getattr(data, name)()
    if img.ndim == 3:
        img = color.rgb2gray(img[..., :3])  # float in [0, 1]
        how = "rgb2gray, "
    else:
        img = img.astype(np.float64) / 255.0
        how = ""
    h, w = img.shape
    # native resolution (no resampling): central CANVAS x CANVAS crop
    r0, c0 = (h - CANVAS) // 2, (w - CANVAS) // 2
    img = img[r0 : r0 + CANVAS, c0 : c0 + CANVAS]
    how += f"native-resolution central {CANVAS}x{CANVAS} crop (rows {r0}:{r0 + CANVAS}, cols {c0}:{c0 + CANVAS}), "
    how += (
        f"quantised to 8 bit; fixed = central {SIZE}x{SIZE} crop "
        f"(a {margin}px margin of real content is kept for sampling the moving image)"
    )
    img = np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0
    return img, how


# ----------------------------------------------------------------------------
# analytic deformations g = f^{-1}: moving coords -> fixed coords, (x, y) order
# Every g takes points p (..., 2) and a strength t in [0, 1] (t = 0: identity,
# t = 1: the actual deformation) -- t is only used for continuation in Newton.
# ----------------------------------------------------------------------------
CENTRE = np.array([(SIZE - 1) / 2.0, (SIZE - 1) / 2.0])


class Identity:
    kind = "identity"

    def __call__(self, p, t=1.0):
        return np.array(p, dtype=np.float64, copy=True)

    def params(self):
        return {}


class GaussianBumps:
    """g(p) = p + t * w(p) * sum_k a_k exp(-|p - c_k|^2 / (2 s_k^2)).

    w(p) = sin(pi x / (W-1)) * sin(pi y / (H-1)) vanishes on the image
    border, so g (and f) fix the border and map the image onto itself.
    The amplitudes are rescaled so that max |g(p) - p| over the grid equals
    ``target_px``.
    """

    kind = "gaussian_bumps"

    def __init__(self, seed, n_bumps=6, sigma_range=(24.0, 48.0), target_px=5.0):
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.centres = rng.uniform(0.2, 0.8, size=(n_bumps, 2)) * (SIZE - 1)
        self.sigmas = rng.uniform(*sigma_range, size=n_bumps)
        ang = rng.uniform(0, 2 * np.pi, size=n_bumps)
        mag = rng.uniform(0.5, 1.0, size=n_bumps)
        self.amps = np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=1)
        self.target_px = target_px
        grid = pixel_grid()
        peak = np.abs(np.linalg.norm(self._u(grid), axis=-1)).max()
        self.amps = self.amps * (target_px / peak)

    def _u(self, p):
        x, y = p[..., 0], p[..., 1]
        w = np.sin(np.pi * x / (SIZE - 1)) * np.sin(np.pi * y / (SIZE - 1))
        u = np.zeros(p.shape, dtype=np.float64)
        for c, s, a in zip(self.centres, self.sigmas, self.amps):
            e = np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / (2 * s * s))
            u += e[..., None] * a
        return u * w[..., None]

    def __call__(self, p, t=1.0):
        return p + t * self._u(p)

    def params(self):
        return {
            "formula": "g(p) = p + w(p) * sum_k a_k * exp(-|p - c_k|^2 / (2 sigma_k^2)), "
            "w(p) = sin(pi x/(W-1)) sin(pi y/(H-1)); g maps moving -> fixed",
            "seed": self.seed,
            "centres_xy": self.centres.tolist(),
            "sigmas_px": self.sigmas.tolist(),
            "amplitudes_xy_px": self.amps.tolist(),
            "max_abs_g_displacement_px": self.target_px,
        }


class Swirl:
    """Rotation about the centre by an angle that decays with radius.

    g(p) = c + R(alpha(r)) (p - c),  r = |p - c|,
    alpha(r) = theta0 * (1 - (r/R)^2)^3 for r < R, 0 beyond.

    The profile is C^2, compactly supported (exactly the identity outside the
    disc of radius R, so the border is fixed), and the map is a
    diffeomorphism with det J = 1 everywhere (it only shifts the polar
    angle by a function of the radius). f = g^{-1} rotates by -alpha(r).
    """

    kind = "swirl"

    def __init__(self, theta0_deg=100.0, radius_frac=0.35):
        self.theta0 = np.deg2rad(theta0_deg)
        self.theta0_deg = theta0_deg
        self.radius = radius_frac * SIZE
        self.radius_frac = radius_frac

    def angle(self, r):
        s2 = np.clip((r / self.radius) ** 2, 0.0, 1.0)
        return self.theta0 * (1.0 - s2) ** 3

    def rotate(self, p, sign, t):
        q = p - CENTRE
        r = np.hypot(q[..., 0], q[..., 1])
        a = sign * t * self.angle(r)
        ca, sa = np.cos(a), np.sin(a)
        out = np.empty_like(q)
        out[..., 0] = ca * q[..., 0] - sa * q[..., 1]
        out[..., 1] = sa * q[..., 0] + ca * q[..., 1]
        return out + CENTRE

    def __call__(self, p, t=1.0):
        return self.rotate(p, +1.0, t)

    def analytic_inverse(self, p):
        return self.rotate(p, -1.0, 1.0)

    def params(self):
        return {
            "formula": "g(p) = c + Rot(alpha(r)) (p - c), r = |p - c|, "
            "alpha(r) = theta0 * (1 - (r/R)^2)^3 for r < R else 0; "
            "Rot(a) = [[cos a, -sin a], [sin a, cos a]] in (x, y) with y down "
            "(positive = clockwise on screen); g maps moving -> fixed, "
            "f = g^-1 rotates by -alpha(r)",
            "centre_xy": CENTRE.tolist(),
            "theta0_deg": self.theta0_deg,
            "radius_px": self.radius,
            "radius_frac_of_size": self.radius_frac,
            "note": "compactly supported analogue of skimage.transform.swirl "
            "(which uses alpha = strength * exp(-5 ln2 r / radius)); not "
            "pixel-identical to it",
        }


def similarity_matrix(theta, scale, t=1.0):
    """``scale^t Rot(t theta)``: the linear part of a similarity, at fraction ``t`` of the way."""
    a = t * theta
    s = scale ** t
    return s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


class Affine:
    """Rotation by ``angle_deg`` and isotropic scaling by ``scale`` about the
    image centre, applied to the image CONTENT: the content at fixed pixel x
    appears in the moving image at f(x) = c + s Rot(theta) (x - c).
    g = f^{-1}: g(y) = c + (1/s) Rot(-theta) (y - c).
    """

    kind = "affine"

    def __init__(self, angle_deg=8.0, scale=1.05):
        self.angle_deg = angle_deg
        self.theta = np.deg2rad(angle_deg)
        self.scale = scale

    def _mat(self, t):
        return similarity_matrix(self.theta, self.scale, t)

    def __call__(self, p, t=1.0):
        m_inv = np.linalg.inv(self._mat(t))
        return (p - CENTRE) @ m_inv.T + CENTRE

    def analytic_inverse(self, p):
        return (p - CENTRE) @ self._mat(1.0).T + CENTRE

    def params(self):
        a = self._mat(1.0)
        b = CENTRE - a @ CENTRE
        return {
            "formula": "f(x) = A x + b = c + s Rot(theta) (x - c) (fixed -> moving); "
            "g = f^-1 (moving -> fixed); Rot in (x, y) with y down "
            "(positive = clockwise on screen)",
            "angle_deg": self.angle_deg,
            "scale": self.scale,
            "centre_xy": CENTRE.tolist(),
            "A_fixed_to_moving": a.tolist(),
            "b_fixed_to_moving_px": b.tolist(),
        }


class Misaligned:
    """A global similarity misalignment with a smooth local field on top:
    f = A o b^{-1} (fixed -> moving), i.e. g = f^{-1} = b o A^{-1} with
    A(x) = c + t + s Rot(theta) (x - c) and b the windowed Gaussian bumps of
    :class:`GaussianBumps` (moving -> fixed). The content at fixed pixel x,
    locally displaced by the bumps, appears in the moving image rotated by
    theta, enlarged by s and shifted by t.
    """

    kind = "similarity_plus_bumps"

    def __init__(self, angle_deg=22.0, scale=1.1, shift=(8.0, -6.0), seed=5, bump_px=4.0):
        self.angle_deg = angle_deg
        self.theta = np.deg2rad(angle_deg)
        self.scale = scale
        self.shift = np.asarray(shift, dtype=np.float64)
        self.bumps = GaussianBumps(seed=seed, target_px=bump_px)

    def _mat(self, t):
        return similarity_matrix(self.theta, self.scale, t)

    def __call__(self, p, t=1.0):
        m_inv = np.linalg.inv(self._mat(t))
        q = (p - CENTRE - t * self.shift) @ m_inv.T + CENTRE  # A^{-1}(p)
        return self.bumps(q, t)

    def params(self):
        a = self._mat(1.0)
        b = CENTRE + self.shift - a @ CENTRE
        return {
            "formula": "g = f^-1 = bumps o A^-1 (moving -> fixed), A(x) = c + t + s Rot(theta) (x - c) "
            "= A_mat x + b; bumps(p) = p + w(p) * sum_k a_k exp(-|p - c_k|^2 / (2 sigma_k^2)) as for "
            "'smooth'; Rot in (x, y) with y down (positive = clockwise on screen)",
            "angle_deg": self.angle_deg,
            "scale": self.scale,
            "shift_xy_px": self.shift.tolist(),
            "centre_xy": CENTRE.tolist(),
            "A_fixed_to_moving": a.tolist(),
            "b_fixed_to_moving_px": b.tolist(),
            "bumps": self.bumps.params(),
        }


# ----------------------------------------------------------------------------
# numerics
# ----------------------------------------------------------------------------
def pixel_grid(n=SIZE):
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    return np.stack([xs, ys], axis=-1)  # (H, W, 2), (x, y)


def num_jacobian(g, p, t, h=1e-4):
    """J[..., i, j] = d g_i / d p_j by central differences (i, j in (x, y))."""
    ex = np.array([h, 0.0])
    ey = np.array([0.0, h])
    dx = (g(p + ex, t) - g(p - ex, t)) / (2 * h)
    dy = (g(p + ey, t) - g(p - ey, t)) / (2 * h)
    return np.stack([dx, dy], axis=-1)


def solve2(j, r):
    det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
    sx = (j[..., 1, 1] * r[..., 0] - j[..., 0, 1] * r[..., 1]) / det
    sy = (-j[..., 1, 0] * r[..., 0] + j[..., 0, 0] * r[..., 1]) / det
    return np.stack([sx, sy], axis=-1)


def invert(g, x, n_cont=10, inner=4, final_iters=50, tol=1e-12):
    """Solve g(f) = x for f on the points x by damped Newton + continuation."""
    f = x.copy()

    def newton_step(f, t):
        r = g(f, t) - x
        step = solve2(num_jacobian(g, f, t), r)
        nr = np.linalg.norm(r, axis=-1)
        lam = np.ones(nr.shape)
        cand = f - step
        for _ in range(30):  # per-point backtracking
            nc = np.linalg.norm(g(cand, t) - x, axis=-1)
            bad = ~(nc <= nr) & (nr > tol)
            if not bad.any():
                break
            lam = np.where(bad, lam * 0.5, lam)
            cand = f - lam[..., None] * step
        return cand

    for t in np.linspace(0.0, 1.0, n_cont + 1)[1:]:
        for _ in range(inner):
            f = newton_step(f, t)
    for _ in range(final_iters):
        res = np.abs(g(f, 1.0) - x).max()
        if res < tol:
            break
        f = newton_step(f, 1.0)
    res = np.linalg.norm(g(f, 1.0) - x, axis=-1).max()
    return f, float(res)


def jacobian_det_fd(f):
    """det of the Jacobian of f (H, W, 2) by central differences (np.gradient:
    central inside, one-sided on the outermost pixels)."""
    dfx_dy, dfx_dx = np.gradient(f[..., 0])
    dfy_dy, dfy_dx = np.gradient(f[..., 1])
    return dfx_dx * dfy_dy - dfx_dy * dfy_dx


def sample(img, p, order=3, mode="nearest"):
    """img sampled at points p (..., 2) in (x, y) pixel coordinates."""
    return ndimage.map_coordinates(
        img, [p[..., 1], p[..., 0]], order=order, mode=mode, prefilter=True
    )


def ncc(a, b):
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def mutual_info(a, b, bins=32):
    """Histogram mutual information (nats) of two [0, 1] images."""
    h, _, _ = np.histogram2d(a.ravel(), b.ravel(), bins=bins, range=[[0, 1], [0, 1]])
    p = h / h.sum()
    px, py = p.sum(1, keepdims=True), p.sum(0, keepdims=True)
    nz = p > 0
    return float((p[nz] * np.log(p[nz] / (px @ py)[nz])).sum())


def to_u8(a):
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


# ----------------------------------------------------------------------------
# intensity remaps (applied to the warped moving image)
# ----------------------------------------------------------------------------
def remap_inv_sqrt(v):
    return 1.0 - np.sqrt(np.clip(v, 0.0, 1.0))


REMAPS = {
    None: None,
    "inv_sqrt": {
        "fn": remap_inv_sqrt,
        "meta": {
            "name": "inv_sqrt",
            "formula": "moving = 1 - sqrt(warped_fixed)",
            "monotone": "strictly decreasing (non-linear monotone remap plus inversion)",
            "inverse": "warped_fixed = (1 - moving)^2",
            "applied": "to the float warped image, before 8-bit quantisation",
        },
    },
}


# ----------------------------------------------------------------------------
# pairs
# ----------------------------------------------------------------------------
PAIRS = [
    dict(
        name="smooth",
        image="camera",
        deform=lambda: GaussianBumps(seed=1, target_px=5.0),
        remap=None,
        description="smooth random deformation (6 Gaussian bumps, windowed to "
        "zero at the border), max ~5 px",
    ),
    dict(
        name="swirl",
        image="chelsea",
        deform=lambda: Swirl(theta0_deg=100.0, radius_frac=0.35),
        remap=None,
        description="large rotational (swirl) diffeomorphism: 100 deg at the "
        "centre, decaying to 0 at radius 0.35*size",
    ),
    dict(
        name="multimodal",
        image="astronaut",
        deform=lambda: GaussianBumps(seed=3, target_px=5.0),
        remap="inv_sqrt",
        description="smooth random deformation as in 'smooth', moving "
        "intensities remapped by 1 - sqrt(v) (inverted, non-linear): SSD/NCC "
        "fail, mutual information needed",
    ),
    dict(
        name="identity",
        image="gravel",
        deform=lambda: Identity(),
        remap=None,
        description="fixed == moving, zero displacement",
    ),
    dict(
        name="affine",
        image="coins",
        deform=lambda: Affine(angle_deg=8.0, scale=1.05),
        remap=None,
        description="rotation by 8 deg and scaling by 1.05 about the centre "
        "(content of moving = fixed content rotated and enlarged)",
    ),
    dict(
        name="misaligned",
        image="coffee",
        margin=48,
        deform=lambda: Misaligned(angle_deg=22.0, scale=1.1, shift=(8.0, -6.0), seed=5, bump_px=4.0),
        remap=None,
        description="global misalignment (rotation by 22 deg, scaling by 1.1, a 10 px shift) "
        "with a smooth local field (6 Gaussian bumps, max 4 px) on top",
    ),
]


def make_pair(spec):
    name = spec["name"]
    out = OUT_DIR / name
    out.mkdir(parents=True, exist_ok=True)

    margin = spec.get("margin", MARGIN)
    canvas, prep = load_canvas(spec["image"], margin)
    fixed = canvas[margin : margin + SIZE, margin : margin + SIZE]
    g = spec["deform"]()
    grid = pixel_grid()

    # moving(y) = fixed(g(y)), sampled from the canvas (real content around)
    gy = g(grid, 1.0)
    src = gy + margin
    assert src.min() >= 0 and src.max() <= SIZE + 2 * margin - 1, (name, src.min(), src.max())
    if isinstance(g, Identity):
        warped = fixed.copy()
    else:
        warped = sample(canvas, src, order=3, mode="mirror")
    remap = REMAPS[spec["remap"]]
    moving = remap["fn"](np.clip(warped, 0, 1)) if remap else warped
    fixed_u8, moving_u8 = to_u8(fixed), to_u8(moving)

    # f = g^{-1} on the fixed grid
    f, res64 = invert(g, grid)
    disp = (f - grid).astype(np.float32)
    f32 = grid + disp.astype(np.float64)
    res32 = float(np.linalg.norm(g(f32, 1.0) - grid, axis=-1).max())
    assert res64 < 1e-6, (name, res64)
    analytic_err = None
    if hasattr(g, "analytic_inverse"):
        analytic_err = float(np.abs(g.analytic_inverse(grid) - f).max())
        assert analytic_err < 1e-6, (name, analytic_err)

    det = jacobian_det_fd(f32)
    det_g = jacobian_det_fd(gy)
    mag = np.linalg.norm(disp.astype(np.float64), axis=-1)
    oob = (
        (f32[..., 0] < 0)
        | (f32[..., 0] > SIZE - 1)
        | (f32[..., 1] < 0)
        | (f32[..., 1] > SIZE - 1)
    )

    io.imsave(out / "fixed.png", fixed_u8, check_contrast=False)
    io.imsave(out / "moving.png", moving_u8, check_contrast=False)
    np.save(out / "displacement.npy", disp)

    # check: reload the saved files, warp moving back by the saved displacement
    fx = io.imread(out / "fixed.png").astype(np.float64) / 255.0
    mv = io.imread(out / "moving.png").astype(np.float64) / 255.0
    d_loaded = np.load(out / "displacement.npy").astype(np.float64)
    assert np.array_equal(fx, fixed_u8 / 255.0) and np.array_equal(mv, moving_u8 / 255.0)
    warped_back = sample(mv, grid + d_loaded, order=3, mode="nearest")
    target = remap["fn"](fx) if remap else fx
    mask = np.zeros(fx.shape, bool)
    b = CHECK_BORDER
    mask[b:-b, b:-b] = True
    mask &= ~oob
    err = np.abs(warped_back - target)[mask]
    mae_before = float(np.abs(mv - target)[mask].mean())

    meta = {
        "name": name,
        "description": spec["description"],
        "shape": [SIZE, SIZE],
        "files": {
            "fixed": "fixed.png (uint8 grayscale; float image = value / 255)",
            "moving": "moving.png (uint8 grayscale; float image = value / 255)",
            "displacement": "displacement.npy (H, W, 2) float32, pixels, (x, y) order",
        },
        "convention": {
            "displacement": "d(x) = f(x) - x, f maps FIXED pixel coords to MOVING pixel "
            "coords, moving(f(x)) ~= fixed(x) (backward map for grid_sample)",
            "coordinates": "(x, y) = (column, row); pixel centres at integer coords, "
            "origin at the centre of the top-left pixel, y down; "
            "grid_sample normalisation with align_corners=True: u = 2x/(W-1) - 1",
            "generation": "g = f^-1 analytic (moving -> fixed); moving(y) = fixed(g(y)) "
            "by cubic-spline sampling (scipy.ndimage.map_coordinates order=3) of the "
            "source canvas; f = g^-1 by vectorised Newton iteration",
        },
        "source": {
            "image": spec["image"],
            "loader": f"skimage.data.{spec['image']}()",
            "skimage_version": skimage.__version__,
            "credit": CREDITS[spec["image"]],
            "preprocessing": prep,
        },
        "deformation": {"kind": g.kind, "params": g.params()},
        "intensity_remap": remap["meta"] if remap else None,
        "max_displacement_px": float(mag.max()),
        "mean_displacement_px": float(mag.mean()),
        "inverse_residual_max_px": res64,
        "inverse_residual_max_px_float32": res32,
        "inverse_residual_note": "max_x |g(f(x)) - x| (Euclidean, px) for the float64 "
        "Newton solution and for the stored float32 displacement",
        "analytic_inverse_max_abs_err_px": analytic_err,
        "jacobian_det_min": float(det.min()),
        "jacobian_det_max": float(det.max()),
        "jacobian_det_method": "det of the Jacobian of f (from the stored float32 "
        "displacement) by central differences (numpy.gradient, one-sided at the border)",
        "jacobian_det_g_min": float(det_g.min()),
        "injective": bool(det.min() > 0),
        "f_out_of_bounds_fraction": float(oob.mean()),
        "f_maps_into_image": bool(not oob.any()),
        "check_mae": float(err.mean()),
        "check_max_abs_err": float(err.max()),
        "check_mae_before_warp": mae_before,
        "check_method": "reload PNGs and displacement.npy, warped = map_coordinates("
        "moving, x + d(x), order=3, mode='nearest'), MAE |warped - "
        + ("remap(fixed)" if remap else "fixed")
        + f"| in [0,1] intensity units over pixels >= {CHECK_BORDER} px from the "
        "border with f(x) inside the image; check_mae_before_warp is the same "
        "without warping",
        "similarity_fixed_vs_moving": {
            "note": "on the check mask, fixed vs moving without / with warping by "
            "the ground truth; MI = 32-bin histogram mutual information in nats",
            "ncc_before_warp": ncc(fx[mask], mv[mask]),
            "ncc_after_warp": ncc(fx[mask], warped_back[mask]),
            "mi_before_warp": mutual_info(fx[mask], mv[mask]),
            "mi_after_warp": mutual_info(fx[mask], np.clip(warped_back[mask], 0, 1)),
        },
        "generator": "data/make_pairs.py",
        "versions": {
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "scikit-image": skimage.__version__,
        },
    }
    with open(out / "meta.json", "w") as fh:
        json.dump(meta, fh, indent=2)
        fh.write("\n")

    assert meta["injective"], name
    if name == "identity":
        assert np.array_equal(fixed_u8, moving_u8) and not disp.any()
    print(
        f"{name:11s} src={spec['image']:9s} max|d|={meta['max_displacement_px']:7.3f}px "
        f"res={res64:.1e}/{res32:.1e} detJ=[{meta['jacobian_det_min']:.4f}, "
        f"{meta['jacobian_det_max']:.4f}] oob={meta['f_out_of_bounds_fraction']:.4f} "
        f"mae={meta['check_mae']:.4f} (before {mae_before:.4f})"
    )
    return meta


def main(argv=None):
    names = set(argv or [])
    for spec in PAIRS:
        if not names or spec["name"] in names:
            make_pair(spec)


if __name__ == "__main__":
    main(sys.argv[1:])
