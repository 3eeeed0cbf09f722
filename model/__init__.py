"""The MS-Transformer (:func:`build_model`) and its loss (:class:`PoseLoss`)."""

from msapr.model.loss import PoseLoss
from msapr.model.ms_transformer import MSTransformer, build_model

__all__ = ["MSTransformer", "PoseLoss", "build_model"]
