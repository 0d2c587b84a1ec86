"""The VLM contract every planner backend meets: a request (chat messages with PNG images, plus
machine-readable ``facts``) in, the raw answer text out.

Backends: :class:`~qdp.planner.openai_client.OpenAIClient` (any OpenAI-compatible server),
:class:`~qdp.planner.replay.RecordReplayClient` (exact reruns from disk) and
:class:`~qdp.planner.rules.RuleBasedPlanner` (deterministic rules over ``facts``, not a VLM; the
default ``--backend offline``). ``facts`` is the geometric state of the marks in each image (what
the marks show, in metres and pixels): only the rule-based planner reads it, in place of pixels;
remote models never receive it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable


class VlmError(RuntimeError):
    """A VLM backend failed (network, server, recording missing)."""


@dataclass
class VlmMessage:
    """One chat message: ``role`` ("system", "user", "assistant"), text and PNG images."""

    role: str
    text: str
    images: list[bytes] = field(default_factory=list)


@dataclass
class VlmRequest:
    """What the planner asks.

    Attributes:
        kind: ``"identify"``, ``"replan"`` or ``"plan_once"``.
        messages: the conversation, oldest first.
        facts: geometric state of the marks (``current``, ``history``, ``scene``,
            ``identification``, ``mode``); read by :class:`~qdp.planner.rules.RuleBasedPlanner` only.
    """

    kind: str
    messages: list[VlmMessage]
    facts: dict = field(default_factory=dict)

    def key(self) -> str:
        """Hash of the kind, texts and image contents: equal requests have equal keys."""
        h = hashlib.sha256(self.kind.encode())
        for m in self.messages:
            h.update(b"\x00" + m.role.encode() + b"\x00" + m.text.encode())
            for img in m.images:
                h.update(hashlib.sha256(img).digest())
        return h.hexdigest()[:32]


@runtime_checkable
class VlmClient(Protocol):
    """``complete(request) -> str``: the raw answer text (parsed by :mod:`qdp.planner.schema`)."""

    name: str

    def complete(self, request: VlmRequest) -> str: ...
