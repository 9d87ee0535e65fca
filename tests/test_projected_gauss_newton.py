"""Projected Gauss-Newton steps of registration: where the distortion bound stops the
Levenberg-Marquardt candidates, they are projected onto it (kept when the steps converge, else
undone and Adam continues), checked against a box-constrained quadratic, Adam's path on the same
pairs, the bound on all of Z and the certificate."""
import math

import pytest
import torch
import torch.nn.functional as F

import torchppm.registration.newton_optimizer as NO
from torchppm.register import Registration
from torchppm.registration.gauss_newton import lm_step
from torchppm.registration.levels import STEP_SLACK

from test_gauss_newton import blob_image


def quadratic(target):
    t = torch.as_tensor(target, dtype=torch.float64)
    return lambda x: (float(((x - t) ** 2).sum()), 2.0 * (x - t))   # noqa: E731


def test_lm_step_projects_the_candidates_the_bound_stops():
    f = quadratic([2.0, 2.0])
    H = 2.0 * torch.eye(2, dtype=torch.float64)
    x0 = torch.zeros(2, dtype=torch.float64)
    inside = lambda x: bool((x <= 1.0).all())   # noqa: E731
    box = lambda x: x.clamp(max=1.0)            # noqa: E731
    # rejected candidates shrink the step: an admissible point short of the box's corner
    (x1, v1, _), _, hits = lm_step(x0, *f(x0), H, 0.5, f, admissible=inside)
    assert hits == 1 and x1.tolist() == pytest.approx([2 / 3, 2 / 3]) and v1 > 2.0
    # projected: the first candidate (2, 2) becomes the constrained minimum (1, 1)
    (x2, v2, _), _, hits = lm_step(x0, *f(x0), H, 1e-6, f, admissible=inside, repair=box)
    assert hits == 1 and x2.tolist() == [1.0, 1.0] and v2 == pytest.approx(2.0)
    # projections that do not lower the loss count against max_hits
    far = lambda x: torch.full_like(x, -5.0)     # noqa: E731
    out, _, hits = lm_step(x0, *f(x0), H, 1e-6, f, admissible=inside, repair=far, max_hits=2)
    assert out is None and hits == 2


def sine_pair(n=48, amp=0.06, seed=3):
    fixed = blob_image(n, seed)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    grid = torch.stack([xx + amp * torch.sin(math.pi * yy), yy + amp * torch.sin(math.pi * xx)], -1)[None]
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    return fixed, moving


def zoom_pair(n=32, scale=1.6):
    fixed = blob_image(n, 2)
    grid = F.affine_grid(torch.tensor([[[1 / scale, 0, 0], [0, 1 / scale, 0]]]), (1, 1, n, n), align_corners=True)
    return fixed, F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]


def run(fixed, moving, K, max_iter=60):
    reg = Registration(fixed, moving, metric="ncc", grid=6, levels=1, K=K, max_iter=max_iter, collocation=16,
                       optimizer="gauss-newton")
    res = reg.run()
    return reg, res, float(reg.history[-1]["loss"][0])


def never_kept(monkeypatch):
    monkeypatch.setattr(NO, "PROBE_RATIO", -1.0)
    monkeypatch.setattr(NO, "PROBE_LEFT", -1.0)


def test_projected_steps_converge_on_the_bound_in_fewer_steps_than_adam(monkeypatch):
    fixed, moving = sine_pair()
    reg, res, loss = run(fixed, moving, K=1.2)
    opt = reg.level_optimizer
    assert opt.probes_kept == 1 and opt.gauss_newton[0] and opt.projected[0]
    assert opt.reasons[0] == "converged"
    # the steps' own projections are recorded; every map within K (1 + slack) on Z, the last within K
    assert sum(any(h["projected"]) for h in reg.history) >= 2
    worst = [d for h in reg.history for d in h["max_distortion"] if d is not None]
    assert max(worst) <= 1.2 * (1 + STEP_SLACK) + 1e-9 and max(worst) > 1.15
    assert reg.history[-1]["max_distortion"][0] <= 1.2 + 1e-9 and res.certificate.locally_injective
    never_kept(monkeypatch)   # the same pair with Adam after the bound stopped Gauss-Newton
    reg_a, _, loss_a = run(fixed, moving, K=1.2)
    assert not reg_a.level_optimizer.gauss_newton[0] and reg_a.level_optimizer.probes_kept == 0
    assert len(reg.history) < len(reg_a.history) / 3 and loss < 0.8 * loss_a


def test_projected_steps_converge_at_the_projected_tolerance(monkeypatch):
    """Projected steps end the level at the first that gains less than PROJECTED_TOL (the level's
    tol when that is larger); free Gauss-Newton steps at tol."""
    fixed, moving = sine_pair()
    gains = []
    real = NO.GaussNewtonOptimizer.finished

    def spy(self, b, value, iteration):
        done = real(self, b, value, iteration)
        gains.append((self.projected[b], self._gain[b], done))
        return done

    monkeypatch.setattr(NO.GaussNewtonOptimizer, "finished", spy)
    runs = {}
    for tol in (0.0, 1e-2):   # this pair's projected steps gain 0.90, 0.31, 6.3e-3, 2.8e-4
        monkeypatch.setattr(NO, "PROJECTED_TOL", tol)
        gains.clear()
        reg, res, loss = run(fixed, moving, K=1.2)
        proj = [(g, d) for p, g, d in gains if p]
        limit = max(tol, reg.level_optimizer.tol)
        assert proj and reg.level_optimizer.reasons[0] == "converged" and res.certificate.locally_injective
        assert proj[-1][1] and proj[-1][0] < limit and all(g >= limit and not d for g, d in proj[:-1])
        runs[tol] = (len(proj), loss)
    assert runs[1e-2][0] == runs[0.0][0] - 1 and runs[1e-2][1] >= runs[0.0][1]


def test_a_probe_that_does_not_converge_is_undone(monkeypatch):
    never_kept(monkeypatch)
    undone, projections = [], []
    probe, project = NO.GaussNewtonOptimizer._probe, NO.GaussNewtonOptimizer._project
    monkeypatch.setattr(NO.GaussNewtonOptimizer, "_project",
                        lambda self, b, c: projections.append(1) or project(self, b, c))

    def spy(self, b, loss, lam):
        st = self.projection.states[b]
        before = (self.theta(b), self._current[b][0], st.active.indices.clone(), st.theta_good.clone())
        kept = probe(self, b, loss, lam)
        st = self.projection.states[b]
        undone.append(not kept and torch.equal(before[0], self.theta(b)) and before[1] == self._current[b][0]
                      and torch.equal(before[2], st.active.indices) and torch.equal(before[3], st.theta_good))
        return kept

    monkeypatch.setattr(NO.GaussNewtonOptimizer, "_probe", spy)
    reg, res, _ = run(*zoom_pair(), K=1.2, max_iter=20)
    assert undone == [True] and projections      # tried once (with projected candidates), everything put back
    assert not reg.level_optimizer.gauss_newton[0] and res.certificate.locally_injective


def test_projected_steps_that_stall_while_gaining_hand_over_to_adam(monkeypatch):
    fixed, moving = zoom_pair()
    reg, res, loss = run(fixed, moving, K=1.2, max_iter=20)
    opt = reg.level_optimizer
    assert opt.probes_kept == 1 and not opt.gauss_newton[0] and not opt.projected[0]   # stalled, then Adam
    assert reg.history[-1]["max_distortion"][0] <= 1.2 + 1e-9 and res.certificate.locally_injective
    monkeypatch.setattr(NO, "STALLED_GAIN", math.inf)   # a stall always ends the level
    reg_s, _, loss_s = run(fixed, moving, K=1.2, max_iter=20)
    assert reg_s.level_optimizer.gauss_newton[0] and reg_s.level_optimizer.reasons[0] == "converged"
    assert loss < 0.8 * loss_s


def test_bound_cost_benchmark_prints_one_line_per_case_with_its_ratio(capsys):
    import json

    from benchmarks import bound_cost as B

    for bad in ("swirl", "nope:2", "swirl:x", "swirl:0.5"):
        with pytest.raises(ValueError, match="case"):
            B.parse_case(bad)
    assert B.main(["--cases", "misaligned:1.2", "--repeats", "1"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["bench"] == "bound_cost" and rec["pair"] == "misaligned" and rec["K"] == 1.2
    assert rec["time_ratio_vs_unconstrained"] == pytest.approx(rec["bounded_seconds"] / rec["unconstrained_seconds"],
                                                               rel=1e-2)
    # the bound holds and is certified
    assert rec["certified"] and 1.15 < rec["k_max"] <= 1.2 * 1.01 and rec["bounded_folds"] == 0
    assert rec["projections"] >= 1 and rec["bounded_epe_mean_px"] < 0.06
    # the generated pseudo-pair: sums and means over its pairs
    assert B.main(["--cases", "generated:1.2", "--generated", "2", "--size", "64", "--repeats", "1"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["pair"] == "generated" and rec["pairs"] == 2 and rec["K"] == 1.2 and rec["certified"]
    assert len(rec["bounded_seconds_per_pair"]) == 2 and rec["bounded_folds"] == 0
    assert rec["bounded_seconds"] == pytest.approx(sum(rec["bounded_seconds_per_pair"]), abs=2e-3)
    assert rec["bounded_epe_mean_px"] == pytest.approx(sum(rec["bounded_epe_per_pair"]) / 2, abs=1e-3)
    assert 0 < rec["bounded_epe_mean_px"] < 1.0
    with pytest.raises(SystemExit):
        B.main(["--cases", "generated:1.2", "--generated", "0"])


def test_a_batch_takes_the_same_projected_steps_as_its_pairs_one_by_one():
    (f1, m1), (f2, m2) = sine_pair(), sine_pair(amp=0.03, seed=5)
    reg = Registration(torch.stack([f1, f2])[:, None], torch.stack([m1, m2])[:, None], metric="ncc", grid=6,
                       levels=1, K=1.2, max_iter=60, collocation=16, optimizer="gauss-newton")
    res = reg.run()
    assert reg.level_optimizer.projected == [True, False]   # the second pair never reaches the bound
    for i, (f, m) in enumerate(((f1, m1), (f2, m2))):
        one, res1, _ = run(f, m, K=1.2)
        assert one.level_optimizer.projected[0] == reg.level_optimizer.projected[i]
        assert torch.allclose(res1.displacement[0], res.displacement[i], atol=1e-5)


def test_projection_replay_benchmark_times_a_registrations_solves_with_both_solvers(capsys):
    import json

    from benchmarks import projection_replay as P

    assert P.main(["--cases", "misaligned:1.2"]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert recs and all(r["bench"] == "projection_replay" and r["pair"] == "misaligned" for r in recs)
    for r in recs:
        assert r["group"] in ("capped", "exact") and r["solves"] >= 1
        assert r["clarabel_solved"] == r["solves"] and 0 < r["admm_converged"] <= r["solves"]
        assert r["admm_over_clarabel_total"] == pytest.approx(r["admm_ms_total"] / r["clarabel_ms_total"], rel=2e-2)
        # the two solvers' maps agree to the ADMM's margin inside the bound
        assert r["map_max_diff_median"] is not None and r["map_max_diff_median"] < 5e-3
    assert sum(r["solves"] for r in recs) == len(P.record("misaligned", 1.2))
    with pytest.raises(SystemExit):
        P.main(["--cases", "generated:1.2"])
