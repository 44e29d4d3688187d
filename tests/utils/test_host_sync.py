"""HostSyncCounter: the operations that read device values on the host are counted, the others are not."""

import torch

from mad.utils.host_sync import HostSyncCounter


def test_value_and_size_reads_are_counted():
    x = torch.arange(6.0)
    mask = x > 2
    with HostSyncCounter() as syncs:
        x.sum().item()
        bool(mask.any())
        mask.nonzero()
        x[mask]
        x[mask] = 0.0
        torch.unique(x)
        torch.repeat_interleave(torch.tensor([1, 2]))
    assert syncs.counts["_local_scalar_dense"] == 2
    assert syncs.counts["nonzero"] == 1
    assert syncs.counts["index[mask]"] == 1
    assert syncs.counts["index_put_[mask]"] == 1
    assert syncs.counts["_unique2"] == 1
    assert syncs.counts["repeat_interleave"] == 1
    assert syncs.total == 7


def test_fixed_shape_operations_are_not_counted():
    x = torch.arange(6.0)
    ids = torch.tensor([4, 1])
    with HostSyncCounter() as syncs:
        y = torch.where(x > 2, x, 0.0).cumsum(0)
        y[ids] = 1.0  # integer indices: the output size is known
        y.index_add_(0, ids, torch.ones(2))
        torch.nonzero_static(x > 2, size=6)
        torch.repeat_interleave(torch.tensor([1, 2]), output_size=3)
        y.sort()
    assert syncs.total == 0, syncs.counts
