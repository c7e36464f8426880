"""Networks of the CMA diffusion policy: encoders, Cross-Modality Attention, conditional 1-D U-Net."""

from cmaskill.models.cma import CrossModalityAttention, SelfAttention
from cmaskill.models.encoders import ConvImageEncoder, LowDimEncoder, R3MImageEncoder, load_r3m_state_dict
from cmaskill.models.unet import ConditionalUnet1D

__all__ = [
    "ConditionalUnet1D",
    "ConvImageEncoder",
    "CrossModalityAttention",
    "LowDimEncoder",
    "R3MImageEncoder",
    "SelfAttention",
    "load_r3m_state_dict",
]
