"""Frozen vision-language encoders and pooling: camera views + constraint text + robot state -> the latent z the HJ filters read."""

from mjx_hj.vl.encoders import ENCODER_SPECS, Encoder, GTEncoder, HFEncoder, TokenLatents, make_encoder
from mjx_hj.vl.pooling import (POOLINGS, AttentionPooling, MeanPooling, ModalityPooling, make_pooling, mean_pool,
                               modality_pool)

__all__ = [
    "ENCODER_SPECS",
    "POOLINGS",
    "AttentionPooling",
    "Encoder",
    "GTEncoder",
    "HFEncoder",
    "MeanPooling",
    "ModalityPooling",
    "TokenLatents",
    "make_encoder",
    "make_pooling",
    "mean_pool",
    "modality_pool",
]
