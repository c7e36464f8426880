"""cmaskill: multi-modal diffusion policies with Cross-Modality Attention, skill segmentation, hierarchy."""

__version__ = "0.1.0"
