"""Recording a VLM backend's answers to disk, and answering from such a recording (exact reruns)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from qdp.common.files import append_line_durable, write_text_atomic
from qdp.planner.vlm import VlmClient, VlmError, VlmRequest


class RecordReplayClient:
    """Stores every request and answer on disk, or answers from such a recording.

    Layout under ``path``: ``requests/<key>.json`` (kind, message texts, image hashes, the
    answers in order, the recording client's name), ``images/<sha256>.png`` and
    ``log.jsonl`` (one line per call, in order).

    Args:
        path: recording folder.
        inner: the client to record (``mode="record"``); not used for replay.
        mode: ``"record"`` or ``"replay"``. Replaying a request that was not recorded (the
            prompt, images or history differ) raises :class:`VlmError`.
    """

    def __init__(self, path: str | Path, inner: VlmClient | None = None, mode: str = "replay"):
        if mode not in ("record", "replay"):
            raise ValueError(f"mode must be 'record' or 'replay', got {mode!r}")
        if mode == "record" and inner is None:
            raise ValueError("recording needs an inner client to record")
        self.path, self.inner, self.mode = Path(path), inner, mode
        if mode == "replay" and not (self.path / "requests").is_dir():
            raise FileNotFoundError(f"no recording at {self.path} (expected {self.path / 'requests'}/); record one first")
        self.name = f"replay:{self.path}" if mode == "replay" else f"record:{inner.name}"
        self._served: dict[str, int] = {}

    def complete(self, request: VlmRequest) -> str:
        key = request.key()
        f = self.path / "requests" / f"{key}.json"
        if self.mode == "replay":
            if not f.is_file():
                raise VlmError(
                    f"no recorded answer for this {request.kind} request (key {key}) in {self.path}: the prompt, "
                    "images or history differ from the recording; record again with --backend record")
            rec = json.loads(f.read_text())
            k = self._served.get(key, 0)
            self._served[key] = k + 1
            answers = rec["answers"]
            return answers[min(k, len(answers) - 1)]
        answer = self.inner.complete(request)
        (self.path / "requests").mkdir(parents=True, exist_ok=True)
        (self.path / "images").mkdir(parents=True, exist_ok=True)
        hashes = []
        for m in request.messages:
            hs = []
            for img in m.images:
                sha = hashlib.sha256(img).hexdigest()
                p = self.path / "images" / f"{sha}.png"
                if not p.exists():
                    p.write_bytes(img)
                hs.append(sha)
            hashes.append({"role": m.role, "text": m.text, "images": hs})
        rec = json.loads(f.read_text()) if f.is_file() else {
            "kind": request.kind, "client": self.inner.name, "messages": hashes, "answers": []}
        rec["answers"].append(answer)
        write_text_atomic(f, json.dumps(rec, indent=1))
        append_line_durable(self.path / "log.jsonl", json.dumps({"key": key, "kind": request.kind, "answer": answer}))
        return answer
