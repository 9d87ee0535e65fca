"""The README's Python example runs as written (from the repository root)."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_example_runs(monkeypatch):
    text = (ROOT / "README.md").read_text()
    code = text.split("```python", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(ROOT)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    assert ns["res"].certificate.locally_injective and ns["res"].qc.folds == 0
    assert ns["cert"].locally_injective
    assert float((ns["x"] - ns["dom"].grid(32, 32)).abs().max()) < 1e-8
    assert tuple(ns["field"].shape) == (1, 256, 256, 2)
