"""The Compressor-VLA policy: vision tower -> instruction-guided compressor -> LLM -> action head."""

from crl.modules.compressor import (
    FiLM,
    MLPProjector,
    SemanticTaskCompressor,
    SpatialRefinementCompressor,
    TokenCompressor,
)
from crl.modules.config import VARIANTS, CompressorConfig, LLMConfig, PolicyConfig, VisionConfig
from crl.modules.policy import (
    CompressorVLADecoder,
    CompressorVLAEncoder,
    CompressorVLAPolicy,
    make_closed_loop_actor,
    with_init_tracker,
)
from crl.modules.vla import CompressorVLA

__all__ = [
    "FiLM", "MLPProjector", "SemanticTaskCompressor", "SpatialRefinementCompressor", "TokenCompressor",
    "VARIANTS", "CompressorConfig", "LLMConfig", "PolicyConfig", "VisionConfig",
    "CompressorVLADecoder", "CompressorVLAEncoder", "CompressorVLAPolicy", "make_closed_loop_actor", "with_init_tracker",
    "CompressorVLA",
]
