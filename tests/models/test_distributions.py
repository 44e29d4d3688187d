"""Two-hot, symlog, categorical latents and free bits against closed forms."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.models.distributions import (
    TwoHot,
    categorical_from_noise,
    categorical_kl,
    categorical_mode,
    categorical_sample,
    free_bits_kl,
    symexp,
    symlog,
    unimix_probs,
)


@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=32))
@settings(max_examples=50, deadline=None)
def test_symlog_symexp_inverse(values):
    x = torch.tensor(values, dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-9, atol=1e-9)


@given(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=32))
@settings(max_examples=50, deadline=None)
def test_two_hot_round_trip(values):
    two_hot = TwoHot(255)
    target = torch.tensor(values, dtype=torch.float32)
    weights = two_hot.encode(target)
    assert torch.allclose(weights.sum(-1), torch.ones_like(target))
    assert ((weights > 0).sum(-1) <= 2).all() and (weights >= 0).all()
    assert torch.allclose(two_hot.decode(weights), target, rtol=1e-4, atol=1e-4)


def test_two_hot_hand_case_and_clamp():
    two_hot = TwoHot(bins=5, low=-2.0, high=2.0)  # bins at symlog values -2, -1, 0, 1, 2
    weights = two_hot.encode(torch.tensor([symexp(torch.tensor(0.25)).item(), 1e9]))
    assert torch.allclose(weights[0], torch.tensor([0.0, 0.0, 0.75, 0.25, 0.0]))
    assert torch.allclose(weights[1], torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0]))  # clamped to the last bin
    logits = torch.log(torch.tensor([0.0, 0.0, 0.75, 0.25, 0.0]) + 1e-30)
    assert (
        abs(
            two_hot.loss(logits, torch.tensor(symexp(torch.tensor(0.25)).item())).item()
            - (-(0.75 * math.log(0.75) + 0.25 * math.log(0.25)))
        )
        < 1e-5
    )


def test_unimix_and_straight_through_sample():
    logits = torch.tensor([[[50.0, 0.0, 0.0, 0.0]]], requires_grad=True)
    probs = unimix_probs(logits, 0.01)
    assert torch.allclose(probs, torch.tensor([[[0.9925, 0.0025, 0.0025, 0.0025]]]), atol=1e-6)
    sample = categorical_sample(logits, 0.01, torch.Generator().manual_seed(0))
    assert torch.allclose(sample.detach().sum(-1), torch.ones(1, 1))
    (sample * torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0  # gradient flows through the probabilities


def test_categorical_sample_frequencies_match_the_unimix_probabilities():
    """The inverse-CDF draw against its distribution: 40,000 draws of each of 8 random groups (skewed and flat
    logits, 16 classes) land in each class at its unimix probability (within 5 standard errors, every class
    reachable, no class outside the range)."""
    g = torch.Generator().manual_seed(3)
    logits = 4.0 * torch.randn(8, 16, generator=g)
    logits[0] = 0.0  # flat
    logits[1, 5] = 60.0  # one dominant class: the others only through the 1 % mix
    draws = 40_000
    samples = categorical_sample(logits.expand(draws, 8, 16), 0.01, torch.Generator().manual_seed(4)).detach()
    samples = samples.round()  # (the straight-through value is the one-hot up to float rounding)
    assert torch.equal(samples.sum(-1), torch.ones(draws, 8))
    frequency = samples.mean(0)  # [8, 16]
    probs = unimix_probs(logits, 0.01)
    standard_error = (probs * (1 - probs) / draws).sqrt()
    assert ((frequency - probs).abs() <= 5 * standard_error + 1e-6).all()
    assert (frequency > 0).all()


def test_kl_and_free_bits():
    p = torch.tensor([[0.5, 0.5], [0.9, 0.1]])
    q = torch.tensor([[0.25, 0.75], [0.5, 0.5]])
    expected = sum(
        pi * math.log(pi / qi)
        for row_p, row_q in zip(p.tolist(), q.tolist(), strict=True)
        for pi, qi in zip(row_p, row_q, strict=True)
    )
    kl = categorical_kl(p, q)
    assert abs(kl.item() - expected) < 1e-6
    assert categorical_kl(p, p).abs().item() < 1e-7
    # free bits: per sample, below the floor the value is the floor and the gradient is zero
    values = torch.tensor([0.3, 2.5], requires_grad=True)
    clipped = free_bits_kl(values, 1.0)
    assert clipped.tolist() == [1.0, 2.5]
    clipped.sum().backward()
    assert values.grad.tolist() == [0.0, 1.0]


def test_gumbel_max_draws_follow_the_unimix_probabilities_and_a_constant_gives_the_mode():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 5, generator=g) * 2
    constant = categorical_from_noise(logits, 0.01, torch.full((3, 5), 0.5))
    assert torch.equal(constant, categorical_mode(logits))
    draws = 20000
    noise = torch.rand(draws, 3, 5, generator=g)
    frequency = categorical_from_noise(logits.expand(draws, 3, 5), 0.01, noise).mean(0)
    assert torch.allclose(frequency, unimix_probs(logits, 0.01), atol=0.015)
