"""ACE scene-coordinate regression: encoder, head, mapping, RANSAC relocalisation, pretraining."""

from marepo.ace.encoder import Encoder, EncoderConfig
from marepo.ace.head import Head, HeadConfig

__all__ = ["Encoder", "EncoderConfig", "Head", "HeadConfig"]
