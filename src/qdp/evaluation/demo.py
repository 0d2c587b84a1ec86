"""The main job for now: the hard-coded screw motion on one_leg, as a video and a summary.

Later issues replace the motion with the trained hierarchical policy; the outputs keep their
shape: ``<out>/demo.mp4`` and ``<out>/summary.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from qdp.common.files import write_json_atomic

from qdp.common.video import VideoWriter, caption


def run_hardcoded_demo(
    out_dir: str | Path,
    seed: int = 0,
    hole: str = "hole3",
    cameras: tuple[str, ...] = ("front", "right"),
    image_size: tuple[int, int] = (240, 320),
    max_steps: int = 400,
    video: bool = True,
) -> dict:
    """Run the hard-coded grasp-insert-screw motion of leg4 on one_leg and record it.

    The tabletop starts in the fixture corner (stabilize is the scripted expert's job, a later
    issue) with the legs at FurnitureBench's default layout plus low randomness.
    """
    from qdp.scripted.hardcoded import HardcodedScrewMotion
    from qdp.sim.env import AssemblyEnv

    out_dir = Path(out_dir)
    env = AssemblyEnv(furniture="one_leg", randomness="low", image_size=image_size, max_episode_steps=max_steps)
    obs, info = env.reset(seed=seed, options={"tabletop_in_corner": True})
    spec = env.furniture
    leg, hole_id = spec.part_id("leg4"), spec.contact_id(hole)
    motion = HardcodedScrewMotion(spec, leg, hole_id)
    t0 = time.perf_counter()
    sim_time = 0.0
    phases: dict[str, int] = {}
    inserted_at = None
    writer = VideoWriter(out_dir / "demo.mp4", fps=10) if video else None
    steps = 0
    try:
        while True:
            action = motion.act(obs)
            t = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(action)
            sim_time += time.perf_counter() - t
            steps += 1
            phases[motion.phase] = phases.get(motion.phase, 0) + 1
            if inserted_at is None and obs["engaged"][hole_id] == leg:
                inserted_at = steps
            if writer is not None:
                views = [env.render_camera(c, depth=False, segmentation=False).rgb for c in cameras]
                status = "assembled" if info["success"] else ("inserted" if inserted_at else "")
                writer.add(caption(np.concatenate(views, axis=1), f"step {steps:3d}  {motion.phase:9s} {status}"))
            if terminated or truncated or motion.finished:
                break
        # Retreat so the video ends on the assembled table (the episode is over; the env is
        # still stepped for the pictures only).
        if writer is not None and info["success"]:
            from qdp.scripted.hardcoded import R_DOWN
            from qdp.assembly.transforms import rot6d_action

            up = obs["robot"]["ee_pos"] + [0.0, -0.08, 0.18]
            for k in range(12):
                env.step(rot6d_action(up, R_DOWN, -1.0))
                views = [env.render_camera(c, depth=False, segmentation=False).rgb for c in cameras]
                writer.add(caption(np.concatenate(views, axis=1), f"step {steps:3d}  done      assembled"))
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.__exit__(RuntimeError, None, None)
        raise
    finally:
        env.close()
    summary = {
        "task": "one_leg",
        "motion": "hard-coded grasp, insert, screw (no learning)",
        "seed": seed,
        "leg": "leg4",
        "hole": hole,
        "success": bool(info["success"]),
        "assembled": info["assembled"],
        "steps": steps,
        "inserted_at_step": inserted_at,
        "steps_per_phase": phases,
        "sim_unstable": bool(info["sim_unstable"]),
        "wall_time_s": round(time.perf_counter() - t0, 2),
        "sim_steps_per_s": round(steps / max(sim_time, 1e-9), 1),
        "video": str(out_dir / "demo.mp4") if video else None,
    }
    write_json_atomic(out_dir / "summary.json", summary)
    return summary
