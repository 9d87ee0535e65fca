"""``python -m benchmarks.paper [--quick] [--out DIR] [--threads N] [--only NAME ...]`` from the
repository root: the same run as ``benchmarks/paper_figures.py``."""
from .cli import main

main()
