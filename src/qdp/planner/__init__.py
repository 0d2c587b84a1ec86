"""The high level: segmentation, Set-of-Mark marks, VLM clients (and the rule-based planner that stands in
for one), the VLM-PC loop and its evaluation."""

from qdp.planner.loop import PlannerAnswerError, PlannerConfig, PlanStep, VlmPlanner
from qdp.planner.marks import Mark, MarkTracker, draw_marks
from qdp.planner.openai_client import OpenAIClient
from qdp.planner.replay import RecordReplayClient
from qdp.planner.rules import RuleBasedPlanner
from qdp.planner.schema import AnswerError
from qdp.planner.segmenter import Sam2Segmenter, Segment, Segmenter, SimSegmenter
from qdp.planner.vlm import VlmClient, VlmError, VlmRequest

__all__ = [
    "AnswerError", "Mark", "MarkTracker", "OpenAIClient", "PlanStep", "PlannerAnswerError",
    "PlannerConfig", "RecordReplayClient", "RuleBasedPlanner", "Sam2Segmenter", "Segment", "Segmenter", "SimSegmenter",
    "VlmClient", "VlmError", "VlmPlanner", "VlmRequest", "draw_marks",
]
