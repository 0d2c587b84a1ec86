"""QDP's low level: the query-centric encoder, the per-skill diffusion decoders and their runtime."""

from qdp.policies.qdp.config import PRESETS, DecoderConfig, EncoderConfig, TrainConfig, get_preset
from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.policies.qdp.runtime import QdpPolicy, TerminalConfig, load_qdp

__all__ = ["PRESETS", "DecoderConfig", "EncoderConfig", "TrainConfig", "get_preset", "SkillDecoder",
           "QueryCentricEncoder", "QdpPolicy", "TerminalConfig", "load_qdp"]
