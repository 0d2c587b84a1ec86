"""Network blocks shared by the policies: PointNet, the FiLM-conditioned temporal U-Net,
EMA of weights and min-max normalisation."""

from qdp.models.ema import EMA
from qdp.models.normalizer import Normalizer
from qdp.models.pointnet import PointNet
from qdp.models.unet1d import ConditionalUnet1D

__all__ = ["EMA", "Normalizer", "PointNet", "ConditionalUnet1D"]
