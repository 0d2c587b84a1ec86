"""Loading exported QDP models (kept for imports; see :mod:`qdp.policies.registry`)."""

from qdp.policies.registry import load_model

__all__ = ["load_model"]
