"""The MS-Transformer (:func:`build_model`), its loss (:class:`PoseLoss`) and the pose
convention (:mod:`msapr.model.pose`). The model classes load on first use, so importing
``msapr.model.pose`` stays light."""

from __future__ import annotations

from typing import Any

__all__ = ["MSTransformer", "PoseLoss", "build_model"]


def __getattr__(name: str) -> Any:
    if name == "PoseLoss":
        from msapr.model.loss import PoseLoss

        return PoseLoss
    if name in ("MSTransformer", "build_model"):
        from msapr.model import ms_transformer

        return getattr(ms_transformer, name)
    raise AttributeError(f"module 'msapr.model' has no attribute {name!r}")
