"""Tensors from torch files without running pickled code, the pre-1.6 format included.

``torch.load(weights_only=True)`` reads the zip format that ``torch.save`` writes; recent
torch releases refuse the older format under it, and that is the format of
``efficientnet_pytorch``'s released weights (the ``tiny`` preset's Lite0 file among them) and
of some reference checkpoints. For such a file, ``torch.load`` runs with a pickle module whose
unpickler resolves only the names that a state dict of tensors needs (tensors, parameters,
typed storages, ordered dicts), so no other callable in the file can run.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

_STORAGES = ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short", "Char", "Byte",
             "Bool")
ALLOWED = frozenset(
    {("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2"),
     ("torch._utils", "_rebuild_parameter"), ("torch._utils", "_rebuild_parameter_with_state")}
    | {("torch", f"{kind}Storage") for kind in _STORAGES}
)


class _StateDictUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in ALLOWED:
            raise pickle.UnpicklingError(
                f"{module}.{name} is not part of a state dict of tensors; refusing to load it")
        return super().find_class(module, name)


class _StateDictPickle:
    """What ``torch.load`` takes as ``pickle_module``: an ``Unpickler`` and a ``load``."""

    Unpickler = _StateDictUnpickler

    @staticmethod
    def load(file, **kwargs) -> Any:
        return _StateDictUnpickler(file, **kwargs).load()


def load_tensors(path: str | Path) -> Any:
    """``torch.load(path, weights_only=True)``, or for a file in the pre-1.6 format the same
    restriction by :data:`ALLOWED`; on the CPU. Raises what ``torch.load`` raises."""
    if zipfile.is_zipfile(path):
        return torch.load(path, map_location="cpu", weights_only=True)
    return torch.load(path, map_location="cpu", weights_only=False,
                      pickle_module=_StateDictPickle)
