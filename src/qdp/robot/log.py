"""The deployment log: every step of a run, for ``qdp replay`` afterwards.

A folder::

    meta.json       what ran (configuration, models' checksums, calibration, safety limits) and,
                    once the run ends, its summary; written atomically
    events.jsonl    one JSON line per event, in order: ``start``, ``decision`` (the planner's
                    answer and query), ``step`` (time, the command before and after the safety
                    filter, what the filter changed, the low level's estimate, timings),
                    ``skill_end``, ``stop`` (why the arm was stopped), ``end``
    frames/         ``<step>.npz``: each camera's depth in mm (uint16, compressed), the
                    encoder's cloud (float16) — every ``frames_every`` steps until the folder
                    holds ``max_frames_mb`` of them; the planner's images as ``plan_<k>.png``

No simulator state is written (on hardware there is none): a real run is inspected from what
the rig and the arm gave the loop. Events are flushed as they are written and synced at every
decision and at the end: a kill loses at most the step in flight, and a torn last line is
dropped by the reader (:func:`qdp.common.files.read_jsonl`).
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import numpy as np

from qdp.common.files import read_jsonl, write_bytes_atomic, write_json_atomic
from qdp.common.video import VideoWriter, caption

SCHEMA = "qdp-deploy-log"


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()] if v.dtype.kind == "f" else v.tolist()
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return round(f, 6) if np.isfinite(f) else str(f)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


class DeployLog:
    """Writes one run's log (module docstring).

    Args:
        folder: the log folder (created; an existing log there is refused, so nothing is overwritten).
        meta: what ran (JSON-serialisable).
        max_frames_mb: size cap of ``frames/``.
        frames_every: keep the frames of every this many control steps (0: none).
    """

    def __init__(self, folder, meta: dict, max_frames_mb: float = 200.0, frames_every: int = 5):
        self.folder = Path(folder)
        if (self.folder / "meta.json").exists():
            raise FileExistsError(f"{self.folder} already holds a deployment log; give a new --log folder "
                                  "(logs are never overwritten)")
        if self.folder.exists() and not self.folder.is_dir():
            raise FileExistsError(f"{self.folder} is a file; give a folder for the log")
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        self.max_frames_bytes = int(max_frames_mb * 1e6)
        self.frames_every = int(frames_every)
        self.frame_bytes = 0
        self.capped = False
        self.meta = {"schema": SCHEMA, "schema_version": 1, "status": "running",
                     "created": time.strftime("%Y-%m-%dT%H:%M:%S"), **_jsonable(meta)}
        write_json_atomic(self.folder / "meta.json", self.meta)
        self._f = open(self.folder / "events.jsonl", "ab")
        self.n_events = 0

    def event(self, kind: str, sync: bool = False, **fields) -> None:
        rec = {"type": kind, **_jsonable(fields)}
        self._f.write((json.dumps(rec, separators=(",", ":")) + "\n").encode())
        self._f.flush()
        if sync:
            os.fsync(self._f.fileno())
        self.n_events += 1

    def frames(self, step: int, frames=None, cloud: np.ndarray | None = None) -> str | None:
        """Keep the depth images of ``frames`` (a FrameSet) and ``cloud (N, 3)`` of control step
        ``step`` when due and under the cap; returns the file name or None."""
        if self.frames_every <= 0 or step % self.frames_every or self.capped:
            return None
        arrays = {}
        if frames is not None:
            for f, t in zip(frames.frames, frames.stamps):
                z = np.nan_to_num(f.metric_depth(), nan=0.0, posinf=0.0, neginf=0.0)
                arrays[f"depth_{f.name}"] = np.clip(np.round(z * 1000.0), 0, 65535).astype(np.uint16)
                arrays[f"stamp_{f.name}"] = np.array(t, dtype=np.float64)
        if cloud is not None:
            arrays["cloud"] = np.asarray(cloud, dtype=np.float16)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        data = buf.getvalue()
        if self.frame_bytes + len(data) > self.max_frames_bytes:
            self.capped = True
            self.event("frames_capped", step=step, bytes=self.frame_bytes)
            return None
        name = f"{step:06d}.npz"
        write_bytes_atomic(self.folder / "frames" / name, data, durable=False)
        self.frame_bytes += len(data)
        return name

    def png(self, name: str, data: bytes) -> None:
        """A planner image, PNG bytes, as ``frames/<name>.png``."""
        write_bytes_atomic(self.folder / "frames" / f"{name}.png", bytes(data), durable=False)

    def close(self, summary: dict) -> None:
        """End the run: the summary goes into ``meta.json``."""
        if self._f.closed:
            return
        self.event("end", sync=True, **summary)
        self._f.close()
        self.meta.update(status="finished", summary=_jsonable(summary), frames_bytes=self.frame_bytes,
                         frames_capped=self.capped)
        write_json_atomic(self.folder / "meta.json", self.meta)


def is_deploy_log(path) -> bool:
    p = Path(path) / "meta.json"
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("schema") == SCHEMA
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False


def read_log(folder) -> tuple[dict, list[dict]]:
    """``(meta, events)`` of a deployment log (a run killed before its end has status
    ``running`` and no ``end`` event; its events up to the kill are all there)."""
    folder = Path(folder)
    if not is_deploy_log(folder):
        raise ValueError(f"{folder} is not a deployment log (no meta.json of schema {SCHEMA!r}); "
                         "give the --log folder of a qdp deploy run")
    meta = json.loads((folder / "meta.json").read_text())
    ev = folder / "events.jsonl"
    return meta, (read_jsonl(ev) if ev.exists() else [])


def summarize_log(folder) -> dict:
    """What a person checks first: outcome, decisions, steps, what the safety layer did, the
    step timings (median / 95th percentile / overruns) and the stop, if any."""
    meta, events = read_log(folder)
    steps = [e for e in events if e["type"] == "step"]
    dec = [e for e in events if e["type"] == "decision"]
    stops = [e for e in events if e["type"] == "stop"]
    end = next((e for e in events if e["type"] == "end"), None)
    wall = np.array([e["timing"]["total_s"] for e in steps if "timing" in e], dtype=float)
    notes: dict = {}
    for e in steps:
        for n in e.get("notes", []):
            notes[n] = notes.get(n, 0) + 1
    budget = float(meta.get("safety", {}).get("step_budget_s", 0.1))
    return {"folder": str(folder), "status": meta.get("status"), "outcome": (end or {}).get("outcome"),
            "decisions": [d.get("query") for d in dec], "steps": len(steps),
            "safety_notes": notes, "stops": [s.get("reason") for s in stops],
            "step_wall_s": {"median": round(float(np.median(wall)), 4) if len(wall) else None,
                            "p95": round(float(np.percentile(wall, 95)), 4) if len(wall) else None,
                            "over_budget": int((wall > budget).sum())},
            "frames_files": len(list((Path(folder) / "frames").glob("*.npz"))),
            "judge": (end or {}).get("judge")}


def render_log_video(folder, out, fps: int = 2) -> Path:
    """An MP4 of a log's kept frames: each camera's depth (colour-mapped, 0.3–1.5 m) side by
    side, captioned with the step, the query and what the safety filter changed."""
    from matplotlib import colormaps

    meta, events = read_log(folder)
    steps = {e["frames"]: e for e in events if e["type"] == "step" and e.get("frames")}
    files = sorted((Path(folder) / "frames").glob("*.npz"))
    if not files:
        raise ValueError(f"{folder} keeps no frames (the run logged with --frames-every 0, or stopped first)")
    cmap = colormaps["viridis"]
    with VideoWriter(out, fps=fps) as vw:
        for f in files:
            with np.load(f) as z:
                tiles = []
                for k in sorted(n for n in z.files if n.startswith("depth_")):
                    d = z[k].astype(np.float32) / 1000.0
                    rgb = (cmap(np.clip((d - 0.3) / 1.2, 0, 1))[..., :3] * 255).astype(np.uint8)
                    rgb[d <= 0] = 0
                    tiles.append(rgb)
            e = steps.get(f.name, {})
            text = (f"step {e.get('step', f.stem)}  t {e.get('t', 0):.1f} s  {e.get('query', '')}"
                    + (f"  safety: {','.join(e['notes'])}" if e.get("notes") else ""))
            vw.add(caption(np.concatenate(tiles, axis=1), text))
    return Path(out)


__all__ = ["DeployLog", "SCHEMA", "is_deploy_log", "read_log", "render_log_video", "summarize_log"]
