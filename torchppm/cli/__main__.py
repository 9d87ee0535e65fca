"""``python -m torchppm.cli``: the ``torchppm`` command."""
from . import run

run()
