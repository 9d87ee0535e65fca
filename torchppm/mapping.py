"""``PlanarMap``: ``f(x) = A x + b + sum_i c_i f_i(x)`` over a basis, batched.

Functional core (:func:`evaluate`, :func:`evaluate_grid`, :func:`invert`) and a thin
``nn.Module`` holding the coefficients ``coeffs: (B, n, 2)`` and ``affine: (B, 2, 3)``
(``[A | b]``) as parameters, so optimisers and autograd reach them.
"""
from __future__ import annotations

import logging
from typing import Any, Optional, Tuple, Union

import torch
from torch import nn

from ._checks import as_tensor, check_finite, check_int, check_points
from .bases import Basis, from_description
from .domain import Domain, mesh

__all__ = ["PlanarMap", "evaluate", "evaluate_grid", "invert"]

log = logging.getLogger(__name__)


def evaluate(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, points: torch.Tensor,
             jacobian: bool = True) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Values and Jacobians of the map.

    Args:
        coeffs: ``(B, n, 2)``; affine: ``(B, 2, 3)`` as ``[A | b]``.
        points: ``(N, 2)`` shared by the batch, or ``(B, N, 2)``.
    Returns:
        ``(B, N, 2)`` values and ``(B, N, 2, 2)`` Jacobians (``None`` if not asked).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(8, 8), (4, 4))
    >>> A = torch.tensor([[[2.0, 0, 0.1], [0, 1.0, 0]]], dtype=torch.float64)
    >>> v, J = evaluate(b, torch.zeros(1, b.n, 2, dtype=torch.float64), A,
    ...                 torch.tensor([[0.5, 0.5]], dtype=torch.float64))
    >>> v.tolist(), J[0, 0].tolist()
    ([[[1.1, 0.5]]], [[2.0, 0.0], [0.0, 1.0]])
    """
    A, b = affine[..., :2], affine[..., 2]
    if points.ndim == 2:
        v, J = basis.combine(coeffs, points, 1 if jacobian else 0)
        v = v + torch.einsum("bij,nj->bni", A, points) + b.unsqueeze(1)
    else:
        parts = [basis.combine(coeffs[i:i + 1], points[i], 1 if jacobian else 0) for i in range(points.shape[0])]
        v = torch.cat([p[0] for p in parts], 0) + torch.einsum("bij,bnj->bni", A, points) + b.unsqueeze(1)
        J = torch.cat([p[1] for p in parts], 0) if jacobian else None
    if jacobian:
        J = J + A.unsqueeze(1)
    return v, J


def evaluate_grid(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, xs: torch.Tensor,
                  ys: torch.Tensor, jacobian: bool = True) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Map on the regular grid ``xs (nx,) x ys (ny,)``: values ``(B, ny, nx, 2)`` and Jacobians
    ``(B, ny, nx, 2, 2)`` (``None`` unless ``jacobian``), by the basis' grid path (separable
    for B-splines).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(8, 8), (4, 4))
    >>> eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    >>> xs = ys = torch.tensor([0.0, 1.0], dtype=torch.float64)
    >>> v, _ = evaluate_grid(b, torch.zeros(1, b.n, 2, dtype=torch.float64), eye, xs, ys, jacobian=False)
    >>> v[0].tolist()
    [[[0.0, 0.0], [1.0, 0.0]], [[0.0, 1.0], [1.0, 1.0]]]
    """
    v, J = basis.combine_grid(coeffs, xs, ys, 1 if jacobian else 0)
    A, b = affine[..., :2], affine[..., 2]
    gy, gx = torch.meshgrid(ys.to(v.dtype), xs.to(v.dtype), indexing="ij")
    P = torch.stack([gx, gy], -1)  # (ny, nx, 2)
    v = v + torch.einsum("bij,yxj->byxi", A, P) + b[:, None, None, :]
    if jacobian:
        J = J + A[:, None, None]
    return v, J


#: backtracking halvings of a Newton step before a point counts as stalled
_BACKTRACKS = 8


def _newton_step(J: torch.Tensor, r: torch.Tensor, lim: float) -> torch.Tensor:
    """``J^-1 r`` for ``J: (N, 2, 2)``, ``r: (N, 2)`` (``r`` itself where ``J`` is singular),
    shortened to length ``lim`` at most."""
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    ok = det.abs() > 1e-14
    adj = torch.stack([torch.stack([J[:, 1, 1], -J[:, 0, 1]], -1),
                       torch.stack([-J[:, 1, 0], J[:, 0, 0]], -1)], -2)
    step = torch.einsum("nij,nj->ni", adj, r) / torch.where(ok, det, torch.ones_like(det)).unsqueeze(-1)
    step = torch.where(ok.unsqueeze(-1), step, r)  # fixed-point step where J is singular
    sn = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
    return step * torch.clamp(lim / sn.clamp_min(1e-300), max=1.0)


def invert(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, targets: torch.Tensor,
           tol: float = 1e-10, max_iter: int = 50, coarse: int = 48) -> Tuple[torch.Tensor, torch.Tensor]:
    """Solve ``f(x) = y`` by damped Newton from a coarse-inverse starting guess.

    The one Newton inverse of the package (:meth:`PlanarMap.inverse`,
    :func:`torchppm.warp.deform_image`). Each iteration runs only on the points still active:
    a point leaves once its residual is at most ``tol`` (converged) or when a backtracking line
    search finds no step that decreases its residual (stalled -- mostly targets outside
    ``f(domain)``, which never converge), so the cost follows the hard points, not
    ``max_iter`` passes over all of them. Steps never increase a point's residual and never
    move a point by more than a tenth of the domain's diameter.

    Args:
        basis: the basis of the map.
        coeffs: ``(B, n, 2)``; affine: ``(B, 2, 3)`` as ``[A | b]``.
        targets: ``(B, N, 2)`` points ``y`` in model units.
        tol: a point has converged when ``|f(x) - y| <= tol`` (model units).
        max_iter: Newton iterations at most.
        coarse: the forward map is tabulated on a ``coarse x coarse`` grid of the domain's
            bounding rectangle; each ``y`` starts at the grid point whose image is nearest.
    Returns:
        ``x: (B, N, 2)`` and the residual norms ``(B, N)``. Points outside ``f(domain)``
        converge to the extension of ``f`` where it is invertible, or keep a large residual.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), (5, 5))
    >>> A = torch.tensor([[[1.1, 0.2, 0.05], [-0.1, 0.9, 0.0]]], dtype=torch.float64)
    >>> x = torch.rand(1, 10, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    >>> y = x @ A[:, :, :2].transpose(1, 2) + A[:, :, 2]
    >>> xi, res = invert(b, torch.zeros(1, b.n, 2, dtype=torch.float64), A, y)
    >>> bool((xi - x).abs().max() < 1e-9), bool(res.max() <= 1e-10)
    (True, True)
    """
    B, N, _ = targets.shape
    dom = basis.domain
    with torch.no_grad():
        c, a = coeffs.detach(), affine.detach()
        xs, ys = dom.grid_axes(coarse, coarse, dtype=targets.dtype, device=targets.device)
        G = mesh(xs, ys)
        FG, _ = evaluate(basis, c, a, G, jacobian=False)  # (B, M, 2)
        x = torch.empty_like(targets)
        chunk = max(1, 2_000_000 // G.shape[0])
        for bi in range(B):
            for s in range(0, N, chunk):
                d = torch.cdist(targets[bi, s:s + chunk], FG[bi])
                x[bi, s:s + chunk] = G[d.argmin(dim=1)]
        res = torch.empty(B, N, dtype=targets.dtype, device=targets.device)
        lim = 0.1 * dom.diameter  # damping: never move more than a tenth of the domain at once
        for bi in range(B):
            cb, ab = c[bi:bi + 1], a[bi:bi + 1]
            xb, yb = x[bi], targets[bi]
            fx, _ = evaluate(basis, cb, ab, xb, jacobian=False)
            rb = torch.linalg.vector_norm(fx[0] - yb, dim=-1)
            act = torch.nonzero(~(rb <= tol), as_tuple=True)[0]
            for _ in range(max_iter):
                if act.numel() == 0:
                    break
                xa, ya = xb[act], yb[act]
                fa, J = evaluate(basis, cb, ab, xa, jacobian=True)
                r = fa[0] - ya
                step = _newton_step(J[0], r, lim)
                r0 = torch.linalg.vector_norm(r, dim=-1)
                t = torch.ones_like(r0)
                for _ in range(_BACKTRACKS):  # halve the step where the residual does not decrease
                    xn = xa - t.unsqueeze(-1) * step
                    fn, _ = evaluate(basis, cb, ab, xn, jacobian=False)
                    rn = torch.linalg.vector_norm(fn[0] - ya, dim=-1)
                    worse = rn > r0
                    if not bool(worse.any()):
                        break
                    t = torch.where(worse, 0.5 * t, t)
                keep = rn <= r0
                xb[act] = torch.where(keep.unsqueeze(-1), xn, xa)
                rb[act] = torch.where(keep, rn, r0)
                act = act[(rb[act] > tol) & keep]  # drop the converged and the stalled points
            res[bi] = rb
    return x, res


def _warn_if_far(domain: Domain, points: torch.Tensor) -> bool:
    """Log a warning (and return True) if ``points (..., 2)`` lie far outside ``domain``'s
    bounding box (see :meth:`PlanarMap.forward`)."""
    with torch.no_grad():
        p = points.detach()
        ext = torch.tensor(domain.extent, dtype=p.dtype, device=p.device)
        out = torch.linalg.vector_norm(torch.clamp(-p, min=0) + torch.clamp(p - ext, min=0), dim=-1)
        dmax, dmin = torch.stack([out.max(), out.min()]).tolist()
    diam = domain.diameter
    if dmax > 10.0 * diam or dmin > diam:
        log.warning("PlanarMap: points up to %.3g model units outside the domain's bounding box [0, %.3g] x "
                    "[0, %.3g]; the map takes model units, not pixels (pixels / %g: domain.pixel_to_model, "
                    "or torchppm.transforms.transform_points for image coordinates)",
                    dmax, domain.extent[0], domain.extent[1], domain.scale)
        return True
    return False


class PlanarMap(nn.Module):
    """A planar map over a basis; the identity when built without coefficients.

    Args:
        basis: any :class:`~torchppm.bases.Basis`.
        coeffs: optional ``(B, n, 2)`` or ``(n, 2)`` initial coefficients.
        affine: optional ``(B, 2, 3)`` or ``(2, 3)`` initial ``[A | b]``.
        batch_size: ``B`` when neither is given.
        dtype: parameter dtype (float64 by default: the maths runs in float64).

    Coefficients that require grad (a network's output, ``(B, n, 2)``) keep their autograd
    graph: the map stores them (cast to ``dtype``) as buffers instead of new parameters, so
    ``pmap(x)``, its Jacobians and fields are differentiable w.r.t. the given tensors
    (:meth:`set_theta` and :func:`~torchppm.projection.project_` then raise: use
    :class:`~torchppm.projection_layer.CertifiedProjection` to project such coefficients).

    Unbatched points ``(N, 2)`` on a map with ``B = 1`` give ``(N, 2)`` outputs; otherwise
    outputs are ``(B, N, 2)``.

    >>> from torchppm import BSplineBasis, Domain
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(8, 8), (4, 4)))
    >>> with torch.no_grad():
    ...     m.affine[0, 0, 2] = 0.25  # a translation by 0.25 model units in x
    >>> p = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    >>> m(p).tolist(), m.inverse(m(p).detach()).tolist(), m.jacobian(p)[0].tolist()
    ([[0.75, 0.5]], [[0.5, 0.5]], [[1.0, 0.0], [0.0, 1.0]])
    """

    def __init__(self, basis: Basis, coeffs: Any = None, affine: Any = None, batch_size: int = 1,
                 dtype: torch.dtype = torch.float64, device: Optional[Union[str, torch.device]] = None) -> None:
        super().__init__()
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        batch_size = check_int(batch_size, "batch_size", lo=1)
        self.basis = basis
        n = basis.n
        if coeffs is not None:
            c = check_finite(as_tensor(coeffs, "coeffs", dtype=dtype, device=device), "coeffs")
            if c.ndim == 2:
                c = c.unsqueeze(0)
            if c.ndim != 3 or tuple(c.shape[1:]) != (n, 2):
                raise ValueError(f"coeffs: expected shape (B, {n}, 2), got {tuple(c.shape)}")
            batch_size = c.shape[0]
        if affine is not None:
            a = check_finite(as_tensor(affine, "affine", dtype=dtype, device=device), "affine")
            if a.ndim == 2:
                a = a.unsqueeze(0)
            if a.ndim != 3 or tuple(a.shape[1:]) != (2, 3):
                raise ValueError(f"affine: expected shape (B, 2, 3), got {tuple(a.shape)}")
            if coeffs is not None and a.shape[0] != batch_size:
                if a.shape[0] == 1:
                    a = a.expand(batch_size, 2, 3)
                elif batch_size != 1:  # coeffs of batch 1 are broadcast below
                    raise ValueError("affine: batch size differs from coeffs")
            batch_size = a.shape[0]
        if coeffs is None:
            c = torch.zeros(batch_size, n, 2, dtype=dtype, device=device)
        elif c.shape[0] != batch_size:
            if c.shape[0] == 1:
                c = c.expand(batch_size, n, 2)
            else:
                raise ValueError("coeffs: batch size differs from affine")
        if affine is None:
            a = torch.zeros(batch_size, 2, 3, dtype=dtype, device=device)
            a[:, 0, 0] = 1.0
            a[:, 1, 1] = 1.0
        if c.requires_grad or a.requires_grad:
            # tensors of the caller's autograd graph (e.g. a network's output): kept as buffers,
            # not wrapped into new Parameters, so f and its Jacobians stay differentiable w.r.t.
            # them (the map then has no parameters of its own; set_theta refuses)
            self.register_buffer("coeffs", c)
            self.register_buffer("affine", a)
        else:
            self.coeffs = nn.Parameter(c.clone())
            self.affine = nn.Parameter(a.clone())

    # ------------------------------------------------------------------ properties
    @property
    def domain(self) -> Domain:
        return self.basis.domain

    @property
    def batch_size(self) -> int:
        return int(self.coeffs.shape[0])

    def extra_repr(self) -> str:
        return f"basis={self.basis!r}, batch_size={self.batch_size}"

    # ------------------------------------------------------------------ evaluation
    def _prep(self, points: Any) -> Tuple[torch.Tensor, bool]:
        p = check_points(points, "points", dtype=self.coeffs.dtype, device=self.coeffs.device)
        if p.ndim == 3 and p.shape[0] != self.batch_size:
            raise ValueError(f"points: batch size {p.shape[0]} differs from the map's {self.batch_size}")
        squeeze = p.ndim == 2 and self.batch_size == 1
        return p, squeeze

    def forward(self, points: Any) -> torch.Tensor:
        """``points: (N, 2)`` or ``(B, N, 2)`` model units -> ``f(points)``, same layout.

        Points far outside the domain (one more than 10 diameters beyond its bounding box, or
        all of them more than one diameter beyond it) log a warning, once per map: they are
        mostly pixel coordinates given where model units are expected (results unchanged).
        """
        p, squeeze = self._prep(points)
        if not getattr(self, "_far_warned", False) and p.numel() and not torch.compiler.is_compiling():
            self._far_warned = _warn_if_far(self.domain, p)
        v, _ = evaluate(self.basis, self.coeffs, self.affine, p, jacobian=False)
        return v[0] if squeeze else v

    def jacobian(self, points: Any) -> torch.Tensor:
        """``points: (N, 2)`` or ``(B, N, 2)`` -> Jacobians ``(N, 2, 2)`` or ``(B, N, 2, 2)``.

        Analytic (basis gradients), differentiable with respect to the coefficients.
        """
        p, squeeze = self._prep(points)
        _, J = evaluate(self.basis, self.coeffs, self.affine, p, jacobian=True)
        return J[0] if squeeze else J

    def evaluate(self, points: Any) -> Tuple[torch.Tensor, torch.Tensor]:
        """Values and Jacobians in one pass, always batched: ``(B, N, 2)``, ``(B, N, 2, 2)``."""
        p, _ = self._prep(points)
        return evaluate(self.basis, self.coeffs, self.affine, p, jacobian=True)

    def evaluate_grid(self, xs: torch.Tensor, ys: torch.Tensor, jacobian: bool = True):
        """On the grid ``xs (nx,) x ys (ny,)``: ``(B, ny, nx, 2)`` and ``(B, ny, nx, 2, 2)``."""
        dt, dev = self.coeffs.dtype, self.coeffs.device
        return evaluate_grid(self.basis, self.coeffs, self.affine, xs.to(dt).to(dev), ys.to(dt).to(dev), jacobian)

    def sampling_grid(self, shape: Optional[Tuple[int, int]] = None) -> torch.Tensor:
        """``f`` at the pixel centres of an ``(h, w)`` image of the domain, normalized for
        ``grid_sample(..., align_corners=True)``: :func:`torchppm.warp.sampling_grid`.

        Returns ``(B, h, w, 2)``; the identity map gives the identity grid at any ``shape``.
        """
        from .warp import sampling_grid  # warp builds every grid_sample field (it imports this module)

        return sampling_grid(self, shape)

    def displacement(self, shape: Optional[Tuple[int, int]] = None) -> torch.Tensor:
        """``f(x) - x`` in pixels of the domain's image at the pixel centres, ``(B, h, w, 2)``
        (:func:`torchppm.warp.displacement_and_grid`)."""
        from .warp import displacement_and_grid

        return displacement_and_grid(self, shape)[0]

    def inverse(self, points: Any, tol: float = 1e-10, max_iter: int = 50,
                return_residual: bool = False):
        """Solve ``f(x) = points`` by Newton's method (see :func:`invert`).

        ``points: (N, 2)`` or ``(B, N, 2)`` model units; returns the same layout (and the
        residual norms when ``return_residual``).
        """
        p, squeeze = self._prep(points)
        if p.ndim == 2:
            p = p.unsqueeze(0).expand(self.batch_size, -1, -1)
        x, res = invert(self.basis, self.coeffs, self.affine, p, tol=tol, max_iter=max_iter)
        if squeeze:
            x, res = x[0], res[0]
        return (x, res) if return_residual else x

    # ------------------------------------------------------------------ utilities
    def theta(self) -> torch.Tensor:
        """All linear parameters stacked: ``(B, n + 3, 2)`` for features ``[f_1..f_n, x, y, 1]``."""
        return torch.cat([self.coeffs, self.affine.transpose(1, 2)], dim=1)

    def set_theta(self, theta: torch.Tensor) -> None:
        """In-place inverse of :meth:`theta` (no autograd); ``theta: (B, n + 3, 2)``."""
        n = self.basis.n
        if not isinstance(self.coeffs, nn.Parameter):
            raise RuntimeError("set_theta: this map holds tensors of an autograd graph (built from "
                               "coefficients that require grad); an in-place update would cut it. "
                               "Use torchppm.projection_layer.CertifiedProjection to project them, "
                               "or build the map from detached tensors")
        if not isinstance(theta, torch.Tensor):
            raise TypeError(f"theta: expected a tensor of shape {(self.batch_size, n + 3, 2)}, "
                            f"got {type(theta).__name__}")
        if tuple(theta.shape) != (self.batch_size, n + 3, 2):
            raise ValueError(f"theta: expected shape {(self.batch_size, n + 3, 2)}, got {tuple(theta.shape)}")
        check_finite(theta, "theta")
        with torch.no_grad():
            self.coeffs.copy_(theta[:, :n])
            self.affine.copy_(theta[:, n:].transpose(1, 2))

    def detached_copy(self) -> "PlanarMap":
        """A new map with copies of the coefficients, cut from the autograd graph."""
        return PlanarMap(self.basis, self.coeffs.detach().clone(), self.affine.detach().clone(),
                         dtype=self.coeffs.dtype, device=self.coeffs.device)

    #: ``(fixed, moving)`` :class:`~torchppm.images.ImageMeta` of the images the map registers
    #: (their spacing, origin and direction), or ``None``: set by :meth:`load` of a map saved with them
    image_meta: Optional[Tuple[Any, Any]] = None

    def save(self, path: str, meta: Any = None, moving_meta: Any = None) -> None:
        """Save basis description, domain and coefficients (``torch.save``), and the images'
        geometry: ``meta`` / ``moving_meta``, the fixed / moving image's
        :class:`~torchppm.images.ImageMeta` (``moving_meta`` defaults to ``meta``; both default
        to :attr:`image_meta`), which :func:`~torchppm.transforms.transform_points` uses."""
        from .images import _geometry_record, _meta_pair

        dom, geometry = self.domain, _geometry_record(_meta_pair(meta, moving_meta, self.image_meta))
        torch.save({
            "format": "torchppm.PlanarMap/1",
            "domain": dom.describe(),
            "mask": None if dom.mask is None else dom.mask.cpu(),
            "basis": self.basis.describe(),
            "basis_state": getattr(self.basis, "state", lambda: None)(),
            "coeffs": self.coeffs.detach().cpu(),
            "affine": self.affine.detach().cpu(),
            **({} if geometry is None else {"geometry": geometry}),
        }, path)

    @classmethod
    def load(cls, path: str, map_location: Optional[Union[str, torch.device]] = None) -> "PlanarMap":
        """Load a map written by :meth:`save`.

        The file is read with ``torch.load(..., weights_only=True)``: only tensors and plain
        containers are unpickled, so a crafted file cannot run code. Content that is not a
        saved map (a missing key, a basis description without a required field, wrong types
        or shapes) raises ``ValueError`` naming the problem.

        >>> import os, tempfile
        >>> from torchppm import BSplineBasis, Domain
        >>> p = os.path.join(tempfile.mkdtemp(), "m.pt")
        >>> PlanarMap(BSplineBasis(Domain.from_shape(8, 8), (4, 4))).save(p)
        >>> PlanarMap.load(p).basis.grid
        (4, 4)
        """
        from .images import _geometry_from_record

        d = _read_map_file(path)
        if not isinstance(d, dict) or d.get("format") != "torchppm.PlanarMap/1":
            raise ValueError(f"path: {path!r} is not a saved torchppm PlanarMap")
        try:
            dom, desc, state, coeffs, affine = _checked_content(d)
            basis = from_description(desc, dom, state)
            pmap = cls(basis, coeffs, affine, dtype=coeffs.dtype, device=map_location)
            pmap.image_meta = _geometry_from_record(d.get("geometry"))
            return pmap
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as exc:
            detail = f"missing {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"path: {path!r} holds a malformed PlanarMap: {detail}") from exc


def _read_map_file(path: str) -> Any:
    """``torch.load(path, weights_only=True)``; a ``ValueError`` naming ``path`` for a file that
    cannot be read, is not a ``torch.save`` file, or holds objects that are not loaded."""
    import pickle
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "pickle protocol 4" of a foreign file
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        try:
            with open(path, "rb") as fh:
                head = fh.read(2)
        except OSError:
            head = b""
        if head != b"PK" and head[:1] != b"\x80":  # neither a zip archive (torch.save) nor a pickle
            raise ValueError(f"path: {path!r} is not a saved torchppm PlanarMap (not a torch.save file)") from exc
        raise ValueError(f"path: {path!r} is not a saved torchppm PlanarMap: it holds objects other "
                         "than tensors and plain containers, which are not loaded") from exc
    except OSError as exc:
        raise ValueError(f"path: cannot read {path!r}: {exc.strerror or exc}") from exc
    except Exception as exc:  # not a torch file: truncated, text, another format ...
        raise ValueError(f"path: {path!r} is not a saved torchppm PlanarMap (not a torch.save file: "
                         f"{type(exc).__name__})") from exc


def _checked_content(d: dict) -> Tuple[Domain, dict, Any, torch.Tensor, torch.Tensor]:
    """The parts of a saved map (:meth:`PlanarMap.save`), type-checked: domain, basis
    description, basis state, coeffs ``(n, 2)`` / ``(B, n, 2)``, affine ``(2, 3)`` / ``(B, 2, 3)``."""
    for key in ("domain", "basis", "coeffs", "affine"):
        if key not in d:
            raise KeyError(key)
    dd, desc = d["domain"], d["basis"]
    if not isinstance(dd, dict) or not isinstance(desc, dict):
        raise TypeError("'domain' and 'basis' must be dicts")
    h = check_int(dd.get("height"), "domain height", lo=2)
    w = check_int(dd.get("width"), "domain width", lo=2)
    for key in ("coeffs", "affine"):
        if not isinstance(d[key], torch.Tensor) or not d[key].is_floating_point():
            raise TypeError(f"{key!r} must be a floating-point tensor")
    mask = d.get("mask")
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != (h, w):
            raise ValueError(f"'mask' must be a ({h}, {w}) tensor")
        dom = Domain.from_mask(mask)
    else:
        dom = Domain.from_shape(h, w, spacing=dd.get("spacing"))
    state = d.get("basis_state")
    if state is not None and not isinstance(state, torch.Tensor):
        raise TypeError("'basis_state' must be a tensor or None")
    return dom, desc, state, d["coeffs"], d["affine"]
