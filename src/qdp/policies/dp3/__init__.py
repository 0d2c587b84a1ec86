"""DP3 baseline: 3D Diffusion Policy (compact point encoder + diffusion decoder)."""

from qdp.policies.dp3.modeling import DP3_PRESETS, Dp3Config, Dp3Model

__all__ = ["DP3_PRESETS", "Dp3Config", "Dp3Model"]
