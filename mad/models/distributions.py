"""The DreamerV3 output distributions: symlog, two-hot over symlog bins, straight-through categorical latents.

- :func:`symlog` / :func:`symexp` squash targets of any scale (``symlog(x) = sign(x) ln(1 + |x|)``).
- :class:`TwoHot`: a categorical over fixed bins in symlog space (255 bins on [-20, 20] by default); a scalar
  target is encoded as weights on its two neighbouring bins, the loss is their cross-entropy, and the prediction is
  ``symexp`` of the expected bin. Rewards and values use it.
- :func:`categorical_sample`: one-hot samples of ``[..., groups, classes]`` logits mixed with 1 % uniform
  (``unimix``), with straight-through gradients.
- :func:`categorical_kl` / :func:`free_bits_kl`: the KL between two such latents summed over groups, and the
  DreamerV3 free-bits clip (per sample and time step).
"""

from __future__ import annotations

import torch
from torch import Tensor


def symlog(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


class TwoHot:
    """Two-hot encoding over ``bins`` equally spaced symlog values (``low`` .. ``high``)."""

    def __init__(self, bins: int = 255, low: float = -20.0, high: float = 20.0, device: torch.device | str = "cpu"):
        if bins < 2:
            raise ValueError(f"two-hot needs at least 2 bins, got {bins}")
        self.bins = torch.linspace(low, high, bins, device=device)

    def encode(self, target: Tensor) -> Tensor:
        """Weights [..., bins] on the two bins around ``symlog(target)`` (clamped to the bin range); they sum to 1
        and their weighted mean is ``symlog(target)`` exactly inside the range."""
        bins = self.bins.to(target.device)
        y = symlog(target).clamp(bins[0], bins[-1])
        above = torch.searchsorted(bins, y.detach().contiguous(), right=True).clamp(1, len(bins) - 1)  # [...]
        below = above - 1
        lo, hi = bins[below], bins[above]
        weight_hi = ((y - lo) / (hi - lo)).clamp(0.0, 1.0)
        out = torch.zeros(*y.shape, len(bins), device=target.device, dtype=target.dtype)
        out.scatter_(-1, below[..., None], (1.0 - weight_hi)[..., None])
        out.scatter_add_(-1, above[..., None], weight_hi[..., None])
        return out

    def decode(self, weights: Tensor) -> Tensor:
        """``symexp`` of the expected bin of weights / probabilities [..., bins]."""
        return symexp((weights * self.bins.to(weights.device)).sum(-1))

    def mean(self, logits: Tensor) -> Tensor:
        return self.decode(torch.softmax(logits, -1))

    def loss(self, logits: Tensor, target: Tensor) -> Tensor:
        """Cross-entropy ``-sum(two_hot(target) * log_softmax(logits))`` [...]."""
        return -(self.encode(target).detach() * torch.log_softmax(logits, -1)).sum(-1)


def one_hot(index: Tensor, classes: int, dtype: torch.dtype) -> Tensor:
    """``F.one_hot(index, classes)`` in ``dtype``, as a comparison: ``F.one_hot`` reads the index range on the
    host (a GPU synchronisation per latent sample)."""
    return (index[..., None] == torch.arange(classes, device=index.device)).to(dtype)


def unimix_probs(logits: Tensor, unimix: float) -> Tensor:
    """``(1 - unimix) softmax(logits) + unimix / classes`` over the last axis."""
    probs = torch.softmax(logits, -1)
    return (1.0 - unimix) * probs + unimix / logits.shape[-1]


def categorical_sample(logits: Tensor, unimix: float, generator: torch.Generator | None = None) -> Tensor:
    """One-hot samples [..., groups, classes] of the unimix probabilities, straight-through gradient. Drawn by
    inverse CDF, one uniform per group (``torch.multinomial`` draws an exponential per class: 20x slower)."""
    probs = unimix_probs(logits, unimix)
    cdf = probs.detach().float().cumsum(-1)
    u = torch.rand(*cdf.shape[:-1], 1, generator=generator, device=cdf.device, dtype=cdf.dtype) * cdf[..., -1:]
    index = (cdf <= u).sum(-1).clamp_max(probs.shape[-1] - 1)
    sample = one_hot(index, probs.shape[-1], probs.dtype)
    return sample + probs - probs.detach()


def categorical_from_noise(logits: Tensor, unimix: float, noise: Tensor) -> Tensor:
    """One-hot [..., groups, classes] drawn from the unimix probabilities by the Gumbel-max trick with uniform
    ``noise`` in (0, 1) of the same shape (no gradient): ``argmax(log p - log(-log u))``. Independent uniforms give a
    sample of the distribution :func:`categorical_sample` draws from; a constant ``u`` gives the mode. Why: a
    deployed policy gets its randomness as an input (seeded by the caller), not from a generator in the graph."""
    eps = torch.finfo(noise.dtype).eps
    gumbel = -torch.log(-torch.log(noise.clamp(eps, 1.0 - eps)))
    index = (torch.log(unimix_probs(logits, unimix)) + gumbel).argmax(-1)
    return one_hot(index, logits.shape[-1], logits.dtype)


def categorical_mode(logits: Tensor) -> Tensor:
    """The most likely class of each group as one-hot [..., groups, classes] (no gradient)."""
    return one_hot(logits.argmax(-1), logits.shape[-1], logits.dtype)


def categorical_kl(probs_p: Tensor, probs_q: Tensor) -> Tensor:
    """KL(p || q) of independent categoricals [..., groups, classes], summed over groups: [...]."""
    return (probs_p * (torch.log(probs_p) - torch.log(probs_q))).sum((-2, -1))


def free_bits_kl(kl: Tensor, free_bits: float) -> Tensor:
    """DreamerV3 free bits: ``max(kl, free_bits)`` per sample and step; below the floor there is no gradient."""
    return torch.clamp(kl, min=free_bits)
