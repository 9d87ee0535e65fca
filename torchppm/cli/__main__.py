"""``python -m torchppm.cli``: the ``torchppm`` command."""
import sys

from . import main

sys.exit(main())
