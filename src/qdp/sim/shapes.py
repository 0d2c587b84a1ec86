"""Shape variants of parts: defined in :mod:`qdp.assembly.shapes` (perception samples the same
derived meshes the simulator renders), re-exported here for the scene builder."""

from qdp.assembly.shapes import TWIST_ANGLE, VARIANTS, twist_fraction, variant_mesh, write_twisted_obj

__all__ = ["TWIST_ANGLE", "VARIANTS", "twist_fraction", "variant_mesh", "write_twisted_obj"]
