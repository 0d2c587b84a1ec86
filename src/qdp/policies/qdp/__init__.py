"""QDP's low level: the query-centric encoder, the per-skill diffusion decoders and their runtime.

Light on purpose: importing a sub-module (``config``, ``states``) loads only what it needs. The
parts live in ``config`` (model configurations and presets), ``encoder``, ``decoder``, ``runtime``
(``QdpPolicy``, ``load_qdp``), ``refine``, ``datasets`` and ``train``.
"""
