"""Former home of the lockstep roll-outs; they live in :mod:`qdp.evaluation.runner` now.

Kept so callers outside the evaluation (``qdp.evaluation.onpolicy``) keep working; new code
imports from :mod:`qdp.evaluation.runner`.
"""

from qdp.evaluation.runner import POSE_ERROR_MM, default_setup, failure_cause, run_lockstep

__all__ = ["POSE_ERROR_MM", "default_setup", "failure_cause", "run_lockstep"]
