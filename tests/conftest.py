"""Test-session settings.

Under pytest-xdist (``make test`` runs ``-n 2`` on CI's 2 cores) each worker gets one intra-op
thread: two workers × torch's default threads would oversubscribe the cores, and this code base's
many small ops then spend their time in thread hand-offs.
"""
import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
