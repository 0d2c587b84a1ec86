"""The high level: segmentation, Set-of-Mark marks, VLM clients, the VLM-PC loop and its evaluation."""

from qdp.planner.loop import PlannerAnswerError, PlannerConfig, PlanStep, VlmPlanner
from qdp.planner.marks import Mark, MarkTracker, draw_marks
from qdp.planner.schema import AnswerError
from qdp.planner.segmenter import Sam2Segmenter, Segment, Segmenter, SimSegmenter
from qdp.planner.vlm import (
    OfflineReasoner,
    OpenAIClient,
    RecordReplayClient,
    VlmClient,
    VlmError,
    VlmRequest,
)

__all__ = [
    "AnswerError", "Mark", "MarkTracker", "OfflineReasoner", "OpenAIClient", "PlanStep", "PlannerAnswerError",
    "PlannerConfig", "RecordReplayClient", "Sam2Segmenter", "Segment", "Segmenter", "SimSegmenter",
    "VlmClient", "VlmError", "VlmPlanner", "VlmRequest", "draw_marks",
]
