"""Counting the operations that make the host wait for the device.

On a GPU, reading a value a kernel computed (``.item()``, ``bool(t)``, ``if t.any():``), or running an operation
whose output size depends on the data (``nonzero``, boolean-mask indexing, ``unique``), blocks the Python thread
until the queued kernels finish. :class:`HostSyncCounter` records those operations as they are dispatched, on
any device, so the CPU can check that a code path is free of them: the CUDA run then queues its kernels without
waiting. (Reads that bypass the dispatcher on a CPU tensor, ``.tolist()`` and ``.numpy()``, are not seen here;
:func:`torch.cuda.set_sync_debug_mode` catches them on a GPU.)
"""

from __future__ import annotations

from collections import Counter

import torch
from torch.utils._python_dispatch import TorchDispatchMode

aten = torch.ops.aten

# Output value or size read on the host.
_SYNCING = {
    aten._local_scalar_dense.default,  # .item(), bool(), int(), float(), a 0-d tensor as an index
    aten.is_nonzero.default,
    aten.equal.default,
    aten.nonzero.default,
    aten.masked_select.default,
    aten.unique_dim.default,
    aten._unique2.default,
    aten.unique_consecutive.default,
    aten.bincount.default,
}
_MASK_INDEXING = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default, aten._index_put_impl_.default}


def _is_mask(index) -> bool:
    return isinstance(index, torch.Tensor) and index.dtype in (torch.bool, torch.uint8)


class HostSyncCounter(TorchDispatchMode):
    """``with HostSyncCounter() as syncs: ...`` counts, per operator name, the dispatched operations that read
    device values on the host (``syncs.counts``, ``syncs.total``)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _SYNCING:
            self.counts[str(func.overloadpacket.__name__)] += 1
        elif func in _MASK_INDEXING and any(_is_mask(i) for i in (args[1] if len(args) > 1 else ())):
            self.counts[f"{func.overloadpacket.__name__}[mask]"] += 1
        elif func is aten.repeat_interleave.Tensor and kwargs.get("output_size") is None:
            self.counts["repeat_interleave"] += 1
        return func(*args, **kwargs)
