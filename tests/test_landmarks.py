"""Hard landmarks: positional constraints f(p_l) = q_l inside every projection of registration."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchppm.projection import Projector
from torchppm.register import register
from torchppm.registration.inputs import LandmarkError
from torchppm.socp import InfeasibleError
from tests.test_register_real import FAST, _periodic_pair

SHIFT = 8.0


def _landmarks(n: int = 64):
    rng = np.random.default_rng(0)
    pts = rng.uniform(12, n - 13, size=(10, 2))
    return pts[:6], pts[6:]


def _held_tre(res, held: np.ndarray) -> float:
    d = res.displacement[0].numpy()
    dd = np.stack([ndimage.map_coordinates(d[..., k], [held[:, 1], held[:, 0]], order=1) for k in range(2)], 1)
    return float(np.linalg.norm(dd - [SHIFT, 0.0], axis=1).mean())


def test_hard_landmarks_met_and_held_back_tre_improves():
    fx, mv = _periodic_pair(64, SHIFT)
    used, held = _landmarks()
    res = register(fx, mv, landmarks=(used, used + [SHIFT, 0.0]), landmark_weight="hard", **FAST)
    lm = res.report()["landmarks"]
    assert lm["weight"] == "hard" and res.report()["settings"]["landmark_weight"] == "hard"
    assert max(lm["tre_px"][0]) <= 0.1  # met (to the solver's tolerance, ~1e-10 px here)
    assert min(lm["tre_before_px"][0]) > 7.9
    # every recorded step was projected (the constraints are enforced in each projection)
    assert all(all(r["projected"]) for r in res.history)
    plain = register(fx, mv, **FAST)
    assert _held_tre(plain, held) > 5.0  # intensity alone: one period off
    assert _held_tre(res, held) < 1.0
    assert res.qc.folds == 0 and res.certificate.globally_injective


def test_hard_landmarks_met_when_the_bound_is_inactive():
    """Identical images: nothing drives the map, the bound never binds; the landmarks must still
    hold (each level starts from a projected map)."""
    img = torch.rand(48, 48, generator=torch.Generator().manual_seed(1))
    p = np.array([[20.0, 24.0]])
    res = register(img, img, metric="ssd", landmarks=(p, p + [1.5, -1.0]), landmark_weight="hard",
                   grid=5, levels=2, max_iter=3, collocation=16)
    assert max(res.report()["landmarks"]["tre_px"][0]) <= 0.1
    assert abs(float(res.transform_points(torch.tensor(p)).detach()[0, 0]) - 21.5) <= 0.1


def test_incompatible_hard_landmarks_raise_before_work():
    img = torch.rand(64, 64, generator=torch.Generator().manual_seed(0))
    p = np.array([[20.0, 30.0], [30.0, 30.0]])  # 10 px apart -> 40 px apart: a stretch of 4 > K = 2
    q = np.array([[10.0, 30.0], [50.0, 30.0]])
    with pytest.raises(LandmarkError, match=r"landmarks 0 and 1 are incompatible with K=2.*stretch of 4"):
        register(img, img, K=2.0, landmarks=(p, q), landmark_weight="hard", grid=7, levels=1)
    with pytest.raises(ValueError):  # LandmarkError is a ValueError (and an InfeasibleError)
        register(img, img, K=2.0, landmarks=(p, q), landmark_weight="hard", grid=7, levels=1)
    with pytest.raises(ValueError, match="give K"):
        register(img, img, K=None, landmarks=(p, p), landmark_weight="hard", grid=7, levels=1)


def test_hard_landmarks_infeasible_in_the_projection_raise():
    """A compression by 10 between two landmarks passes the stretch check but no map with
    iso distortion <= 2 meets it: the projection's cone program is infeasible."""
    img = torch.rand(64, 64, generator=torch.Generator().manual_seed(0))
    p = np.array([[12.0, 32.0], [52.0, 32.0]])
    q = np.array([[30.0, 32.0], [34.0, 32.0]])
    with pytest.raises(LandmarkError, match="hard landmarks cannot be met"):
        register(img, img, K=2.0, landmarks=(p, q), landmark_weight="hard", grid=7, levels=1, max_iter=2,
                 collocation=16)


def test_projector_hard_handles():
    from torchppm import BSplineBasis, Domain

    proj = Projector(BSplineBasis(Domain.from_shape(64, 64), (7, 7)), K=2.0, collocation=24)
    th = proj.identity()
    src = torch.tensor([[0.3, 0.5], [0.7, 0.5]], dtype=torch.float64)
    dst = torch.tensor([[0.2, 0.5], [0.8, 0.5]], dtype=torch.float64)  # a stretch of 1.5
    st = proj.new_state(th)
    t, rep = proj.project(th, st, handles=(src, dst))
    assert rep.solved and rep.solver == "clarabel"
    assert proj.handle_residual(t, (src, dst)) < 1e-8
    assert float(proj.distortion(t).max()) <= 2.0
    # already met and inside the bound: skipped
    t2, rep2 = proj.project(t, st, handles=(src, dst))
    assert rep2.status == "skipped" and torch.equal(t2, t)
    far = torch.tensor([[0.45, 0.5], [0.55, 0.5]], dtype=torch.float64)  # stretch 4 > K
    with pytest.raises(InfeasibleError):
        proj.project(th, proj.new_state(th), handles=(far, dst))
    with pytest.raises(ValueError, match="handles"):
        proj.project(th, st, handles=(src, dst[:1]))


def test_cli_landmark_weight_hard(tmp_path):
    import argparse

    from torchppm.cli.common import CLIError
    from torchppm.cli.register_cmd import _real_pair_options

    csv = tmp_path / "pairs.csv"
    csv.write_text("fixed_x,fixed_y,moving_x,moving_y\n10,12,11,12\n")
    ns = argparse.Namespace(init="none", landmarks=str(csv), landmark_weight="hard", fixed_mask=None,
                            moving_mask=None)
    kw = _real_pair_options(ns)
    assert kw["landmark_weight"] == "hard" and kw["landmarks"][1].tolist() == [[11.0, 12.0]]
    ns.landmark_weight = "strong"
    with pytest.raises(CLIError, match="number or 'hard'"):
        _real_pair_options(ns)


def test_exact_soft_landmarks_do_not_spoil_a_multilevel_registration():
    """Six exact landmarks (ground-truth positions) on the bundled swirl at weight 100: the coarse
    levels' weight is scaled by the square of their knot spans' ratio (level_landmark_weight), so
    the grid-7 level is not pulled onto landmarks of a motion finer than its spans (one weight on
    every level: the coarsest level ended at 8.8 px, worse than the identity, and the result at
    1.09 px against 0.099 without landmarks)."""
    from pathlib import Path

    from torchppm.images import read_image

    data = Path(__file__).resolve().parents[1] / "data" / "swirl"
    f, m = read_image(str(data / "fixed.png")), read_image(str(data / "moving.png"))
    gt = np.load(data / "displacement.npy").astype(np.float64)
    p = np.array([(60, 60), (190, 60), (128, 128), (60, 190), (190, 190), (100, 150)], float)
    q = p + gt[p[:, 1].astype(int), p[:, 0].astype(int)]
    res = register(f, m, landmarks=(p, q), landmark_weight=100.0)
    epe = float(np.linalg.norm(res.displacement[0].numpy() - gt, axis=-1).mean())
    assert epe < 0.2, epe
    tre = res.report()["landmarks"]
    assert res.certificate.locally_injective and res.qc.folds == 0
    assert max(tre["tre_px"][0]) < 0.5 and tre["tre_before_px"][0][-1] > 30   # the 35 px landmark is met
