"""Shared test settings.

- The suite uses small batches, where intra-op threading only adds overhead on a shared 2-core machine.
- Hypothesis runs derandomized, so a failure reproduces on every run.
"""

import torch
from hypothesis import settings

torch.set_num_threads(1)
settings.register_profile("mad", derandomize=True, deadline=None)
settings.load_profile("mad")
