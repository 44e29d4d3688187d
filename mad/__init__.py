"""MAD: mapping-aware world models for agile quadrotor flight."""

import os

# torch's OpenMP workers (GNU libgomp) spin ~300,000 iterations (milliseconds) after every parallel region by
# default; on a 2-core machine that keeps the second core busy while the numba grid kernels that follow need it.
# A shorter spin (read when torch loads, so set before the first ``import torch``) keeps back-to-back torch ops
# fast and frees the core soon after.
os.environ.setdefault("GOMP_SPINCOUNT", "10000")
