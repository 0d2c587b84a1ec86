"""The main job, ``qdp demo``: the hierarchy assembling one_leg, then the whole square_table.

For each task the demo builds an environment, the VLM-PC planner (offline rule-based reasoner by
default, or any OpenAI-compatible server) and the low level (the shipped QDP ``cpu`` checkpoints
by default), runs :class:`~qdp.agent.hierarchy.HierarchicalAgent` for the requested episodes and
writes, under ``<out>/``:

- ``<task>_ep<k>.mp4``: the planner camera with the Set-of-Mark overlay tracked through the
  motion, and a side panel with the current query, the planner's reasoning, the queries so far
  (✓ / ✗ by the simulator's predicates) and the legs assembled. Every planner decision is held
  on screen for a second, showing the annotated image exactly as the planner saw it;
- ``summary.json``: per task and episode the outcome, the executed queries and a per-skill
  tally (attempts and successes), written atomically.
"""

from __future__ import annotations

import textwrap
import time
from pathlib import Path

import numpy as np

from qdp.agent.hierarchy import AgentConfig, HierarchicalAgent, QueryRecord, query_name
from qdp.common.files import write_json_atomic
from qdp.common.video import VideoWriter
from qdp.agent.hierarchy import build_low_level, legs_assembled, low_level_choice, planner_scene
from qdp.assembly.furniture import get_furniture
from qdp.evaluation.deployable import check_cloud, observer_factory
from qdp.evaluation.policies import model_folders
from qdp.evaluation.provenance import provenance
from qdp.planner.loop import PlannerConfig, VlmPlanner
from qdp.planner.marks import draw_marks
from qdp.planner.rules import RuleBasedPlanner
from qdp.sim.env import AssemblyEnv

PANEL_W = 256
DEFAULT_CHECKPOINTS = "checkpoints/qdp_cpu_square_table"


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


class VideoObserver:
    """Writes the demo video of one episode (see the module docstring).

    Args:
        path: the mp4 to write (atomically: a ``.partial.mp4`` renamed when complete).
        spec: the furniture.
        title: first line of the panel (task and episode).
        every: render one frame every this many control steps (rendering dominates the demo's
            time: ~0.2–0.3 s per frame with software rendering).
        hold: frames each planner decision stays on screen.
        fps: frame rate of the video.
    """

    def __init__(self, path, spec, title: str, every: int = 4, hold: int = 10, fps: int = 10):
        self.writer = VideoWriter(path, fps=fps)
        self.spec, self.title, self.every, self.hold = spec, title, max(1, every), hold
        self.query_text, self.reasoning = "", ""
        self.records: list[QueryRecord] = []
        self.legs = 0
        self.planner = None

    # -- EpisodeObserver
    def on_decision(self, planner, query) -> None:
        from PIL import Image
        import io

        self.planner = planner
        st = planner.steps[-1]
        self.query_text = query_name(self.spec, query)
        self.reasoning = str((st.parsed or {}).get("reasoning", ""))
        img = np.asarray(Image.open(io.BytesIO(st.image)).convert("RGB"))
        frame = self._compose(img, f"PLANNER step {st.step}: {self.query_text}", banner=True)
        for _ in range(self.hold):
            self.writer.add(frame)

    def on_step(self, env, obs: dict, query, k: int) -> None:
        if k % self.every:
            return

        fr = env.unwrapped.render_camera(self.planner.config.camera)
        marks = self.planner.track(fr, obs)
        img = draw_marks(fr.rgb, marks, numbers=self.planner.config.use_marks)
        self.writer.add(self._compose(img, f"step {k:3d}  {self.query_text}"))

    def on_skill_end(self, record: QueryRecord, env, obs: dict) -> None:
        self.records.append(record)
        self.legs = legs_assembled(self.spec, obs)

    def finish(self, env, obs: dict, text: str) -> None:
        """Close on the final scene (marks tracked to it) with the outcome in the banner."""
        cam = self.planner.config.camera if self.planner is not None else "front"
        fr = env.unwrapped.render_camera(cam)
        img = fr.rgb if self.planner is None else draw_marks(fr.rgb, self.planner.track(fr, obs),
                                                             numbers=self.planner.config.use_marks)
        frame = self._compose(img, text, banner=True)
        for _ in range(self.hold * 2):
            self.writer.add(frame)
        self.writer.close()

    def abort(self) -> None:
        self.writer.__exit__(RuntimeError, None, None)

    # -- drawing
    def _compose(self, img: np.ndarray, head: str, banner: bool = False) -> np.ndarray:
        from PIL import Image, ImageDraw

        H, W = img.shape[:2]
        bar_h = 24
        canvas = Image.new("RGB", (W + PANEL_W, H + bar_h), (24, 24, 24))
        canvas.paste(Image.fromarray(np.asarray(img, dtype=np.uint8)), (0, bar_h))
        d = ImageDraw.Draw(canvas)
        d.rectangle([0, 0, W + PANEL_W, bar_h], fill=(200, 120, 0) if banner else (0, 0, 0))
        d.text((6, 4), head, fill=(255, 255, 255), font=_font(13))
        x, y = W + 8, bar_h + 6
        small, tiny = _font(12), _font(11)
        d.text((x, y), self.title, fill=(255, 255, 255), font=small)
        y += 18
        d.text((x, y), f"legs assembled: {self.legs} / {len(self.spec.targets)}", fill=(120, 220, 120), font=small)
        y += 18
        d.text((x, y), "query:", fill=(180, 180, 180), font=tiny)
        d.text((x + 42, y), self.query_text, fill=(255, 220, 120), font=tiny)
        y += 16
        for line in textwrap.wrap(self.reasoning, 40)[:3]:
            d.text((x, y), line, fill=(170, 170, 170), font=tiny)
            y += 13
        y += 6
        d.text((x, y), "executed (simulator's verdict):", fill=(180, 180, 180), font=tiny)
        y += 15
        rows = self.records[-max(1, (H + bar_h - y) // 13):]
        for r in rows:
            ok = "ok  " if r.success else "FAIL"
            d.text((x, y), f"{ok} {r.name} ({r.steps})", fill=(120, 220, 120) if r.success else (240, 110, 110), font=tiny)
            y += 13
        out = np.asarray(canvas)
        # even dimensions for H.264
        return out[: out.shape[0] // 2 * 2, : out.shape[1] // 2 * 2]


def run_demo(out_dir: str | Path = "outputs/demo", tasks: tuple[str, ...] = ("one_leg", "square_table"),
             episodes: int = 1, seed: int = 0, randomness: str = "med", robot: str = "panda",
             low_level: str = "qdp", checkpoints: str | None = DEFAULT_CHECKPOINTS, make_client=None,
             pose_refine: str | None = "icp-rig", cloud: str = "rendered",
             camera: str = "front", image_size: tuple[int, int] = (240, 320), video: bool = True,
             video_every: int = 4, config: AgentConfig | None = None, progress=None) -> dict:
    """Run the hierarchy on ``tasks`` (``episodes`` each) and write videos and ``summary.json``.

    Args:
        make_client: a function returning a fresh VLM client (default: the offline reasoner).
        low_level: ``qdp``, ``qdp-a``, ``bc``, ``dp3`` or ``expert`` (see
            :func:`~qdp.agent.hierarchy.build_low_level`); ``checkpoints`` its model folder;
            ``pose_refine``: ``"icp-rig"`` (QDP's estimates refined by fitting the parts' meshes, with
            the options for camera clouds), ``"icp"`` (the plain fit, for synthetic clouds) or None.
        cloud: the low level's cloud (:mod:`qdp.evaluation.deployable`): ``rendered`` (default,
            the deployable path: four depth cameras through the rig pipeline) or ``synthetic``
            (the paper's protocol); the expert and QDP-A read true states, so synthetic.
        image_size: ``(H, W)`` of the planner camera (and the video).
        progress: ``progress(str)`` for a line per finished episode.
    Returns the summary (also in ``<out>/summary.json``).
    """

    if check_cloud(cloud) == "rendered" and low_level != "qdp":
        cloud = "synthetic"  # the deployable path estimates the scene with QDP's encoder
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    make_client = make_client or RuleBasedPlanner
    t0 = time.perf_counter()
    summary = {"low_level": low_level, "checkpoints": checkpoints if low_level != "expert" else None,
               "pose_refine": pose_refine if low_level == "qdp" else None, "cloud": cloud,
               "randomness": randomness, "robot": robot, "seed": seed, "tasks": {},
               "provenance": provenance(model_folders(low_level_choice(low_level, checkpoints, seed=seed,
                                                                       pose_refine=pose_refine)))}
    for task in tasks:
        spec = get_furniture(task)
        low = build_low_level(low_level, spec, checkpoints, seed=seed, pose_refine=pose_refine, cloud=cloud, robot=robot)
        env = AssemblyEnv(furniture=task, randomness=randomness, robot=robot, image_size=image_size,
                          max_episode_steps=10**7)
        planner = VlmPlanner(spec, make_client(), config=PlannerConfig(camera=camera), scene=planner_scene(cloud, low))
        agent = HierarchicalAgent(planner, low, config, make_observer=observer_factory(cloud))
        eps = []
        try:
            for e in range(episodes):
                sd = seed + e
                obsv = None
                if video:
                    obsv = VideoObserver(out / f"{task}_ep{e}.mp4", spec, f"{task}  seed {sd}  {low_level}",
                                         every=video_every)
                try:
                    ep = agent.run_episode(env, sd, observer=obsv)
                except BaseException:
                    if obsv is not None:
                        obsv.abort()
                    raise
                if obsv is not None:
                    obsv.legs = ep.legs_assembled
                    obsv.query_text = "done" if ep.outcome in ("success", "planner_done") else ep.outcome
                    obsv.finish(env, agent.last_obs, f"{'ASSEMBLED' if ep.success else 'NOT ASSEMBLED'}: {ep.legs_assembled} of "
                                     f"{ep.n_targets} legs, {len(ep.queries)} skills, {ep.steps} steps ({ep.outcome})")
                d = ep.as_dict()
                d["video"] = str(out / f"{task}_ep{e}.mp4") if video else None
                eps.append(d)
                if progress is not None:
                    progress(f"{task} seed {sd}: {ep.outcome}, {ep.legs_assembled}/{ep.n_targets} legs, "
                             f"{len(ep.queries)} skills, {ep.steps} steps, {ep.wall_time_s} s")
        finally:
            env.close()
        tally = {s: {"attempts": sum(x["per_skill"][s]["attempts"] for x in eps),
                     "successes": sum(x["per_skill"][s]["successes"] for x in eps)} for s in eps[0]["per_skill"]}
        for v in tally.values():
            v["success_rate"] = round(v["successes"] / v["attempts"], 3) if v["attempts"] else None
        summary["tasks"][task] = {"episodes": eps, "per_skill": tally,
                                  "success_rate": round(sum(x["success"] for x in eps) / len(eps), 3),
                                  "legs_assembled": [x["legs_assembled"] for x in eps]}
    summary["wall_time_s"] = round(time.perf_counter() - t0, 1)
    write_json_atomic(out / "summary.json", summary)
    return summary


__all__ = ["DEFAULT_CHECKPOINTS", "VideoObserver", "run_demo"]
