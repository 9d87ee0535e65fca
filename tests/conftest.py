"""Test configuration: one torch thread (the suite is many small operations; on a 2-core
machine thread hand-offs cost more than they save, and results stay deterministic)."""
import torch

torch.set_num_threads(1)
