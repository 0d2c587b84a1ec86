"""BC baseline: a deterministic policy regressing action chunks from the scene cloud and proprioception."""

from qdp.policies.bc.modeling import BcConfig, BcModel, BC_PRESETS

__all__ = ["BcConfig", "BcModel", "BC_PRESETS"]
