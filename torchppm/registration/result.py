"""The outcome of a registration: :class:`RegistrationResult` (maps, warped images, pixel
displacements, certificates, QC, history, landmark errors) and its exports (JSON report,
point transforms, ITK displacement-field transforms)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import torch

from .._checks import check_int
from .._json import to_jsonable
from ..mapping import PlanarMap
from ..qc import QCReport

__all__ = ["RegistrationResult", "settings_record"]

@dataclass
class RegistrationResult:
    """Outcome of :func:`register`.

    Attributes:
        map: the :class:`PlanarMap` (``B`` maps), fixed -> moving coordinates.
        warped: ``(B, C, H, W)`` moving image resampled by the map, ``moving(f(x))``.
        displacement: ``(B, H, W, 2)`` in pixels, ``(x, y)`` order, ``f(x) - x``.
        certificate: certificate of the first (or only) map; ``certificates`` has all.
        qc: quality report of the first (or only) map's displacement (distortions in the domain's
            physical units, like the certificates); ``qcs`` has all.
        history: per iteration: level, iteration, loss per item, seconds, active-set size,
            ``projected`` and ``max_distortion`` on ``Z`` per item (``None`` on the free steps
            between checks, :data:`~torchppm.registration.levels.PROJECT_EVERY`), and
            ``bound_seconds`` per item (the step's wall time in projections and bound checks).
        seconds: wall time of the whole registration; certificate_seconds: of its final
            certificates; affine_seconds: of its start map (the affine stage of ``init``);
            :meth:`timing` has the breakdown.
        settings: the arguments of the run.
        statuses: per map, how the run ended: ``"converged"`` (the finest level's loss
            stopped improving), ``"max_iter"`` (it was still improving when ``max_iter`` ran
            out: raise it), or ``"no_motion"`` (the map is the identity to within 1e-3 px:
            nothing was found to improve, e.g. identical images). ``status`` is the first.

    >>> from torchppm.register import register
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> res = register(img, img, metric="ssd", grid=5, levels=1, max_iter=3)
    >>> res.certificate.globally_injective, sorted(res.report())[:3]
    (True, ['certificates', 'final_loss', 'iterations'])
    """

    map: PlanarMap
    warped: torch.Tensor
    displacement: torch.Tensor
    certificates: List[Any]
    qcs: List[QCReport]
    history: List[Dict[str, Any]]
    seconds: float
    settings: Dict[str, Any] = field(default_factory=dict)
    #: the start affine ``(B, 2, 3)`` in pixels (fixed -> moving) of ``init``, or ``None``
    affine: Optional[torch.Tensor] = None
    #: landmarks: per map the target registration errors (px) before and after, or ``None``
    landmarks: Optional[Dict[str, Any]] = None
    statuses: List[str] = field(default_factory=list)
    certificate_seconds: float = 0.0
    affine_seconds: float = 0.0

    @property
    def status(self) -> Optional[str]:
        """How the run of the first (or only) map ended (see ``statuses``)."""
        return self.statuses[0] if self.statuses else None

    @property
    def certificate(self):
        """The certificate of the first (or only) map."""
        return self.certificates[0]

    @property
    def qc(self) -> QCReport:
        """The quality report of the first (or only) map's displacement."""
        return self.qcs[0]

    def timing(self, digits: Optional[int] = None) -> Dict[str, Any]:
        """Where the wall time went: per level (in order) its ``steps`` (iterations), their
        ``seconds``, of those the ``bound_seconds`` (projections onto the certified-distortion
        set and bound checks, all pairs) and the ``projections`` that ran a cone program (over
        the pairs); ``bound_seconds`` of all levels; ``affine_seconds`` of the start map (the
        affine stage of ``init``, with the level losses it builds); ``certificate_seconds`` of
        the final certificates; ``other_seconds`` the rest (set-up, pyramids, level changes,
        warping, QC). ``digits``: seconds rounded to that many decimals (``None``: as measured).

        >>> from torchppm.register import register
        >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
        >>> t = register(img, img.roll(1, -1), metric="ssd", grid=5, levels=2, max_iter=4).timing()
        >>> [lv["level"] for lv in t["levels"]], sorted(t["levels"][0])
        ([0, 1], ['bound_seconds', 'level', 'projections', 'seconds', 'steps'])
        >>> t["bound_seconds"] == sum(lv["bound_seconds"] for lv in t["levels"])
        True
        """
        levels: List[Dict[str, Any]] = []
        for rec in self.history:
            if not levels or levels[-1]["level"] != rec["level"]:
                levels.append({"level": rec["level"], "steps": 0, "seconds": 0.0, "bound_seconds": 0.0,
                               "projections": 0})
            lv = levels[-1]
            lv["steps"] += 1
            lv["seconds"] += rec["seconds"]
            lv["bound_seconds"] += sum(rec.get("bound_seconds", ()))
            lv["projections"] += sum(rec["projected"])
        steps = sum(lv["seconds"] for lv in levels)
        out = {"levels": levels, "bound_seconds": sum(lv["bound_seconds"] for lv in levels),
               "affine_seconds": self.affine_seconds, "certificate_seconds": self.certificate_seconds,
               "other_seconds": max(0.0, self.seconds - steps - self.affine_seconds - self.certificate_seconds)}
        if digits is None:
            return out
        r = lambda d: {k: round(v, digits) if isinstance(v, float) else v for k, v in d.items()}  # noqa: E731
        return {**r(out), "levels": [r(lv) for lv in levels]}

    def report(self) -> Dict[str, Any]:
        """JSON-safe summary (:func:`torchppm._json.to_jsonable`, non-finite -> ``None``):
        settings, certificates, QC, timings (:meth:`timing`)."""
        return to_jsonable({
            "settings": self.settings,
            "status": self.status,
            "statuses": list(self.statuses),
            "seconds": self.seconds,
            "timing": self.timing(),
            "iterations": len(self.history),
            "certificates": [c.as_dict() for c in self.certificates],
            "qc": [q.as_dict() for q in self.qcs],
            "final_loss": self.history[-1]["loss"] if self.history else None,
            "start_affine_px": None if self.affine is None else self.affine.tolist(),
            "landmarks": self.landmarks,
        })

    def transform_points(self, points: Any, inverse: bool = False, units: str = "physical", meta: Any = None,
                         moving_meta: Any = None) -> torch.Tensor:
        """``points (N, 2)`` ``(x, y)`` of the fixed image -> the moving image (``f``), or back
        (``inverse=True``: the Newton inverse ``f^-1``; NaN where a point has none), in
        physical units (ITK physical points with the images' ``meta`` / ``moving_meta``, else
        the domain's; pixels for unit spacing) or ``units="pixel"``:
        :func:`torchppm.transforms.transform_points`. ``(N, 2)``, or ``(B, N, 2)`` for ``B`` maps.
        """
        from ..transforms import transform_points

        return transform_points(self.map, points, inverse=inverse, units=units, meta=meta, moving_meta=moving_meta)

    def to_itk(self, path: str, meta: Any = None, moving_meta: Any = None, item: int = 0) -> None:
        """Write map ``item``'s displacement as an ITK displacement-field transform (``.nii.gz``,
        ``.nii``, ``.mha``, ``.nrrd``) that SimpleITK and ANTs apply: physical displacement from
        the fixed image's points to the moving image's, on the fixed image's grid
        (:func:`torchppm.itk_io.write_itk_displacement`). ``meta``: the fixed image's
        :class:`~torchppm.images.ImageMeta` (``read_image(..., with_meta=True)``; default: the
        domain's spacing, zero origin, identity direction); ``moving_meta`` when it differs.
        """
        from ..images import ImageMeta
        from ..itk_io import write_itk_displacement

        for name, m in (("meta", meta), ("moving_meta", moving_meta)):
            if m is not None and not isinstance(m, ImageMeta):
                raise TypeError(f"{name}: expected an ImageMeta, got {type(m).__name__}")
        item = check_int(item, "item", lo=0, hi=self.displacement.shape[0] - 1)
        spacing = meta.spacing if meta is not None else getattr(self.map.domain, "spacing", (1.0, 1.0))
        origin = meta.origin if meta is not None else (0.0, 0.0)
        direction = meta.direction if meta is not None else None
        write_itk_displacement(path, self.displacement[item].detach(), spacing=spacing, origin=origin,
                               direction=direction, moving=moving_meta)


def settings_record(reg: Any, metric: str, kind: str, basis: str, grid: int, levels: int, optimizer: str,
                    metric_kwargs: Optional[Dict[str, Any]], channel_weights: Any) -> Dict[str, Any]:
    """:attr:`RegistrationResult.settings`: the arguments of the run of ``reg`` (a
    :class:`~torchppm.register.Registration`; the checked values it holds, and the checked
    ``grid`` / ``levels`` / ``channel_weights`` not stored on it).

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1)
    >>> s = settings_record(reg, "ssd", "iso", "bspline", 5, 1, reg.optimizer, None, None)
    >>> s == reg.settings, s["grid"], s["landmarks"]
    (True, 5, 0)
    """
    cw = channel_weights
    settings = dict(metric=metric, K=reg.K, kind=kind, basis=basis, grid=grid, levels=levels,
                    alpha=reg.alpha, lr=reg.lr_px, optimizer=optimizer,
                    metric_kwargs=dict(metric_kwargs or {}), max_iter=reg.max_iter, tol=reg.tol,
                    collocation=reg.collocation)
    init = reg.init   # a name, a (B, 2, 3) start affine in pixels (recorded as numbers), or a map
    settings.update(init=init if isinstance(init, str) else init.tolist() if isinstance(init, torch.Tensor)
                    else type(init).__name__,
                    overlap=reg.overlap, spacing=list(reg.domain.spacing),
                    channel_weights=None if cw is None else list(cw),
                    landmarks=0 if reg.landmarks is None else len(reg.landmarks[0]),
                    landmark_weight=reg.landmark_weight)
    return settings
