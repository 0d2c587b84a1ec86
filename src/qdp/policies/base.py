"""The contract every policy meets: the scripted expert, QDP, BC and DP3 alike."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from qdp.assembly.skills import Query


@runtime_checkable
class Policy(Protocol):
    """A low-level policy executing one query at a time.

    ``act`` returns an absolute ``(10,)`` action of :class:`qdp.sim.env.AssemblyEnv`
    (``[x, y, z, r6, grip]``); a policy that predicts chunks keeps the chunk it is executing.
    ``done`` is the policy's own terminal check for the query (the paper's sub-task
    transition); evaluation judges success separately with :mod:`qdp.assembly.predicates`.
    """

    def reset(self) -> None: ...

    def act(self, obs: dict, query: Query) -> np.ndarray: ...

    def done(self, obs: dict, query: Query) -> bool: ...
