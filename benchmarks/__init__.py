"""Benchmarks and paper reproductions of torchppm (scripts; not part of the installed package).

Run them from the repository root, e.g. ``.venv/bin/python benchmarks/paper_figures.py --quick``
(each module's docstring says what it runs and prints). Importable as ``benchmarks.*`` with the
repository root on the path (the test suite's ``pythonpath``).
"""
