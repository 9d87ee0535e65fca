"""Where a registration's time goes: :meth:`RegistrationResult.timing` against the history and
against an independent measurement of the projector's solves."""
from __future__ import annotations

import json
import time

import pytest

from tests.test_register import _swirl_pair
from torchppm.projection import Projector
from torchppm.register import register

_OPTS = dict(metric="ncc", grid=11, levels=2, optimizer="adam", lr=2.0, max_iter=25, collocation=32, threads=1)


@pytest.fixture(scope="module")
def swirl():
    return _swirl_pair(size=64, angle_deg=120)


def test_timing_adds_up_and_holds_the_projections(swirl, monkeypatch):
    solves = []
    project = Projector.project

    def timed(self, *a, **k):   # the projector's own solves, timed from outside
        t0 = time.perf_counter()
        out = project(self, *a, **k)
        solves.append((time.perf_counter() - t0, out[1].status))
        return out

    monkeypatch.setattr(Projector, "project", timed)
    t0 = time.perf_counter()
    res = register(*swirl, K=1.6, **_OPTS)
    wall = time.perf_counter() - t0
    t = res.timing()
    levels = t["levels"]
    assert [lv["level"] for lv in levels] == [0, 1]
    assert sum(lv["steps"] for lv in levels) == len(res.history)
    assert sum(lv["seconds"] for lv in levels) == pytest.approx(sum(h["seconds"] for h in res.history), abs=1e-12)
    assert sum(lv["projections"] for lv in levels) == sum(sum(h["projected"]) for h in res.history) > 0
    for lv in levels:
        assert 0.0 <= lv["bound_seconds"] <= lv["seconds"]
    # the bound's seconds hold every solve of the projector (the end of the registration settles
    # nothing here: every level ended on a projected map), and the steps hold the bound's seconds
    bound = sum(lv["bound_seconds"] for lv in levels)
    inside = sum(s for s, _ in solves)
    assert inside <= bound + 1e-6
    assert bound > 0.0 and inside > 0.0
    assert 0.0 < t["certificate_seconds"] and t["other_seconds"] >= 0.0
    total = sum(lv["seconds"] for lv in levels) + t["affine_seconds"] + t["certificate_seconds"] + t["other_seconds"]
    assert total == pytest.approx(res.seconds, rel=1e-9) and res.seconds <= wall
    # in the report (and so in report.json), JSON-safe
    assert json.loads(json.dumps(res.report()["timing"])) == json.loads(json.dumps(t))


def test_unbounded_run_spends_nothing_on_the_bound(swirl):
    res = register(*swirl, K=None, **_OPTS)
    t = res.timing()
    assert all(lv["bound_seconds"] == 0.0 and lv["projections"] == 0 for lv in t["levels"])
    assert all(h["bound_seconds"] == [0.0] for h in res.history)
    assert t["certificate_seconds"] > 0.0   # an unconstrained map is still certified


def test_affine_stage_has_its_own_seconds(swirl, monkeypatch):
    import sys

    mod = sys.modules["torchppm.register"]
    spent = []
    initial = mod.initial_theta

    def timed(*a, **k):
        t0 = time.perf_counter()
        out = initial(*a, **k)
        spent.append(time.perf_counter() - t0)
        return out

    monkeypatch.setattr(mod, "initial_theta", timed)
    res = register(*swirl, K=1.6, init="similarity", **_OPTS)
    t = res.timing()
    assert len(spent) == 1 and spent[0] <= t["affine_seconds"] <= spent[0] + 0.05
    assert res.affine is not None and t["affine_seconds"] > 0.0
    steps = sum(lv["seconds"] for lv in t["levels"])
    assert steps + t["affine_seconds"] + t["certificate_seconds"] + t["other_seconds"] == \
        pytest.approx(res.seconds, rel=1e-9)


def test_timing_figure_checks_its_arguments(swirl, tmp_path):
    pytest.importorskip("matplotlib")
    from torchppm.plotting import timing_figure

    t = register(*swirl, K=None, **_OPTS).timing()
    with pytest.raises(TypeError, match="timings"):
        timing_figure(str(tmp_path / "a.png"), [{"seconds": 1.0}], ["a"])
    with pytest.raises(TypeError, match="labels"):
        timing_figure(str(tmp_path / "a.png"), [t], [1])
    with pytest.raises(ValueError, match="labels"):
        timing_figure(str(tmp_path / "a.png"), [t, t], ["a"])
    assert not (tmp_path / "a.png").exists()
    timing_figure(str(tmp_path / "b.png"), [t], ["unconstrained"])
    assert (tmp_path / "b.png").stat().st_size > 1000
