"""Former home of the single-environment roll-out; it lives in :mod:`qdp.evaluation.runner` now.

Kept so callers outside the evaluation (``qdp.data.collect``, ``benchmarks/expert_quality.py``)
keep working; new code imports from :mod:`qdp.evaluation.runner`.
"""

from qdp.assembly.skills import SKILL_TIMEOUTS as DEFAULT_SKILL_TIMEOUTS
from qdp.evaluation.runner import EpisodeResult, SkillOutcome, StepHook, run_task

__all__ = ["DEFAULT_SKILL_TIMEOUTS", "EpisodeResult", "SkillOutcome", "StepHook", "run_task"]
