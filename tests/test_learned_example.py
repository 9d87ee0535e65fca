"""The learned-registration example runs end to end (``--smoke``: 2 iterations, 32x32 pairs)."""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FIELDS = {"mode", "iterations", "batch", "K", "seconds_per_batch", "projected_fraction_training",
          "test_epe_px_raw", "test_epe_px_projected", "folding_pixels_raw", "folding_pixels_projected",
          "test_epe_px_true_projected"}
FIELDS |= {f"{m}_{w}" for m in ("violating_fraction", "distortion_max", "certified_fraction", "k_max",
                                                "folding_fraction")
           for w in ("true", "true_projected", "raw", "projected")}


def test_learned_registration_smoke(tmp_path):
    out = tmp_path / "lines.jsonl"
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "examples", "learned_registration.py"), "--smoke",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert [d["mode"] for d in lines] == ["inference", "train"]
    for d in lines:
        assert set(d) == FIELDS
        assert d["iterations"] == 2 and d["K"] == 1.25 and d["seconds_per_batch"] > 0
        # the default targets exceed K, so the projection has something to do
        assert d["violating_fraction_true"] > 0.0 and d["distortion_max_true"] > d["K"]
        assert d["certified_fraction_true"] < 1.0 and d["k_max_true"] > d["K"]
        # ... and projecting them certifies them at a small cost in end-point error
        assert d["certified_fraction_true_projected"] == 1.0 and d["k_max_true_projected"] <= d["K"]
        assert d["folding_fraction_true_projected"] == 0.0 and 0 < d["test_epe_px_true_projected"] < 1.0
        # projected predictions: proven <= K on the whole domain, no folding pixel
        assert d["violating_fraction_projected"] == 0.0 and d["distortion_max_projected"] <= d["K"]
        assert d["certified_fraction_projected"] == 1.0 and d["k_max_projected"] <= d["K"]
        assert d["folding_pixels_projected"] == 0 and d["folding_fraction_projected"] == 0.0
        assert d["test_epe_px_raw"] > 0 and d["test_epe_px_projected"] > 0
    assert lines[0]["projected_fraction_training"] is None
    assert 0.0 <= lines[1]["projected_fraction_training"] <= 1.0
