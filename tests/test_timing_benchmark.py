"""benchmarks/timing.py: one JSON line per case from its median run, and the figure."""
from __future__ import annotations

import json

import pytest

from benchmarks import timing as T


def test_timing_benchmark_prints_the_breakdown_and_draws_it(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    for bad in ("swirl", "nope:2", "swirl:x", "swirl:0.5"):
        with pytest.raises(ValueError, match="case"):
            T.parse_case(bad)
    fig = tmp_path / "t.png"
    assert T.main(["--cases", "misaligned:3", "smooth:none", "--repeats", "2", "--figure", str(fig)]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [(r["pair"], r["K"]) for r in recs] == [("misaligned", 3.0), ("smooth", None)]
    for r in recs:
        assert len(r["seconds_runs"]) == 2 and r["seconds"] in r["seconds_runs"]
        t = r["timing"]
        spent = sum(lv["seconds"] for lv in t["levels"]) + t["affine_seconds"] + t["certificate_seconds"] \
            + t["other_seconds"]
        # (the record times the call around register: its argument checks come before the timing starts)
        assert spent == pytest.approx(r["seconds"], abs=0.05)
    assert recs[0]["timing"]["affine_seconds"] > 0.0 and recs[0]["epe_mean_px"] < 0.06   # init="affine"
    assert all(lv["bound_seconds"] == 0.0 for lv in recs[1]["timing"]["levels"])
    assert fig.is_file() and fig.stat().st_size > 1000
    assert all(r["device"] == "cpu" for r in recs)
    with pytest.raises(SystemExit):
        T.main(["--cases", "smooth:3", "--figure", str(tmp_path / "t.pdf")])


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA")
def test_timing_benchmark_refuses_cuda_without_a_gpu(capsys):
    with pytest.raises(SystemExit) as exc:
        T.main(["--cases", "smooth:3", "--device", "cuda"])
    assert exc.value.code == 2 and "torch has no CUDA device here" in capsys.readouterr().err
