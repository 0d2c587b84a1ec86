"""Re-rendering stored episodes from their simulator states."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qdp.assembly.skills import SKILL_NAMES
from qdp.assembly.transforms import mat_to_quat
from qdp.common.video import VideoWriter, caption
from qdp.data.store import DemoStore
from qdp.sim.env import AssemblyEnv


def replay_episode(store_path: str | Path, episode: int, camera: str = "front", out: str | Path | None = None,
                   size: tuple[int, int] = (240, 320), video: bool = True) -> dict:
    """Restore every recorded state of ``episode``, check that the restored part poses equal
    the recorded ones, and (optionally) render ``camera`` to an MP4.

    Returns a report with the largest position / quaternion discrepancy.
    """
    store = DemoStore(store_path)
    sl = store.episode_slice(episode)
    states = store.step_array("sim_state", sl)
    poses = store.step_array("part_poses", sl)
    queries = store.step_array("query", sl)
    env = AssemblyEnv(furniture=store.attrs["furniture"], robot=store.attrs.get("robot", "panda"), image_size=size)
    if states.shape[1] != env.sim.state_size:
        raise ValueError(f"stored states have size {states.shape[1]}, the simulator's are {env.sim.state_size}")
    env.reset(seed=0)
    out = Path(out) if out else Path(str(store.path).rstrip("/") + f"_ep{episode}_{camera}.mp4")
    writer = VideoWriter(out, fps=int(store.attrs.get("control_hz", 10))) if video else None
    pos_err = quat_err = 0.0
    names = SKILL_NAMES
    try:
        for t in range(len(states)):
            env.set_state(states[t])
            p = env.sim.part_poses()

            q = np.array([mat_to_quat(T[:3, :3]) for T in p])
            rec_q = poses[t, :, 3:7] * np.sign(np.sum(poses[t, :, 3:7] * q, axis=1, keepdims=True))
            pos_err = max(pos_err, float(np.abs(p[:, :3, 3] - poses[t, :, :3]).max()))
            quat_err = max(quat_err, float(np.abs(q - rec_q).max()))
            if writer is not None:
                s, i, j = (int(v) for v in queries[t])
                label = f"ep {episode} step {t:4d}  {names[s]} {env.furniture.parts[i].name}" + (
                    f" -> {env.furniture.contacts[j].name}" if j >= 0 else "")
                writer.add(caption(env.render_camera(camera, depth=False, segmentation=False).rgb, label))
        if writer is not None:
            writer.close()
    finally:
        env.close()
    return {
        "store": str(store.path), "episode": episode, "steps": int(len(states)),
        "max_position_error_m": pos_err, "max_quaternion_error": quat_err,
        "states_reproduce_poses": bool(pos_err < 1e-6 and quat_err < 1e-6),
        "video": str(out) if video else None,
    }
