"""The learned-registration example runs end to end (``--smoke``: 2 iterations)."""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_learned_registration_smoke(tmp_path):
    out = tmp_path / "lines.jsonl"
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "examples", "learned_registration.py"), "--smoke",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert [d["mode"] for d in lines] == ["inference", "train"]
    for d in lines:
        assert d["iterations"] == 2 and d["seconds_per_batch"] > 0
        assert d["certified_fraction_projected"] == 1.0 and d["k_max_projected"] <= d["K"]
        assert d["folding_pixels_projected"] == 0 and d["test_epe_px_projected"] >= 0
