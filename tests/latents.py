"""Test helper: the RSSM's latents as straight-through modes instead of samples, so that a loss depends on its
batch alone, not on the RNG stream (of a rank, of a device) that would draw the samples."""

from __future__ import annotations

from contextlib import contextmanager

from mad.models import rssm
from mad.models.distributions import categorical_mode, unimix_probs


@contextmanager
def deterministic_latents():
    def mode(logits, unimix, generator=None):
        probs = unimix_probs(logits, unimix)
        return categorical_mode(logits) + probs - probs.detach()

    original = rssm.categorical_sample
    rssm.categorical_sample = mode
    try:
        yield
    finally:
        rssm.categorical_sample = original
