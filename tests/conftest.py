"""Test configuration: one torch thread (the suite is many small operations; on a 2-core
machine thread hand-offs cost more than they save, and results stay deterministic), and no
test's explicit thread choice (a CLI run's ``--threads``, :func:`torchppm._threads.set_threads`)
leaks into the next."""
import pytest
import torch

from torchppm import _threads

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _no_explicit_threads():
    yield
    if _threads.get_threads() is not None:
        _threads.set_threads(None)
        torch.set_num_threads(1)
