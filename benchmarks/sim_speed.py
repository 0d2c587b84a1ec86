"""Simulator speed on one core: control steps per second and overhead over raw ``mj_step``.

Runs the hard-coded one_leg motion (grasp, insert, screw) ``--episodes`` times and times every
``env.step`` by phase: *free motion* (reaching, before contact), *grasping* (closing,
lifting, carrying and lowering a leg) and *screwing* (the re-grasp and turn cycles). For the
same simulator states it then times the bare physics, ``substeps x mj_step``, and reports the
ratio env-step time / (substeps x mj_step time). One more episode renders the front and wrist
cameras (RGB, depth, segmentation at 240x320) to measure the cost of cameras.

Threads: on square_table, the same free arm motion (a loop above the table) runs with the
four legs screwed in (``four_legs_engaged``) and with none engaged (the legs standing on the
table, ``no_legs_engaged``), alternating, and the ratios of their env-step and bare-physics
times are reported (issue 17: within 1.3x).

    python benchmarks/sim_speed.py --out results/sim_speed.json
    python benchmarks/sim_speed.py --robot kinova_gen3 --out results/kinova/sim_speed.json

Threads are pinned to one (numpy, Mesa's llvmpipe) so the figures are per core.
"""

from __future__ import annotations

import argparse
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import platform  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import qdp  # noqa: E402
from qdp.common.files import write_json_atomic  # noqa: E402
from qdp.sim.env import AssemblyEnv  # noqa: E402

from _hardcoded_motion import HardcodedScrewMotion  # noqa: E402  (beside this script)

PHASES = {
    "pregrasp": "free_motion", "descend": "free_motion",
    "close": "grasping", "lift": "grasping", "carry": "grasping", "lower": "grasping", "settle": "grasping",
    "regrasp": "screwing", "turn": "screwing", "release": "screwing", "unturn": "screwing",
}


def run_episode(env: AssemblyEnv, seed: int, record_states: bool):
    obs, _ = env.reset(seed=seed, options={"tabletop_in_corner": True})
    spec = env.furniture
    motion = HardcodedScrewMotion(spec, spec.part_id("leg4"), spec.contact_id("hole3"))
    rows = []
    while True:
        action = motion.act(obs)
        state = env.get_state() if record_states else None
        t, c = time.perf_counter(), time.thread_time()
        obs, _, terminated, truncated, info = env.step(action)
        dt = time.perf_counter() - t
        rows.append((PHASES.get(motion.phase, "other"), dt, state, time.thread_time() - c))
        if terminated or truncated or motion.finished:
            return rows, bool(info["success"])


def raw_physics_time(env: AssemblyEnv, states: list[np.ndarray], repeats: int = 3,
                     clock=time.perf_counter) -> list[float]:
    """Median time of ``substeps`` bare ``mj_step`` calls from each recorded state."""
    sim = env.sim
    m, d = sim.model, sim.data
    n = sim.config.substeps
    out = []
    for s in states:
        best = []
        for _ in range(repeats):
            sim.set_state(s)
            t = clock()
            for _ in range(n):
                mujoco.mj_step(m, d)
            best.append(clock() - t)
        out.append(float(np.median(best)))
    return out


def free_arm_rows(env: AssemblyEnv, options: dict, steps: int, seed: int):
    """Env-step times and states of a fixed arm loop above the table (no contact)."""
    env.reset(seed=seed, options=options)
    R = np.diag([1.0, -1.0, -1.0])
    rows = []
    for k in range(steps):
        a = 2 * np.pi * k / steps
        pos = [0.42 + 0.06 * np.cos(a), 0.06 * np.sin(a), 0.25 + 0.03 * np.sin(2 * a)]
        action = np.concatenate([pos, R[:, 0], R[:, 1], [-1.0]])
        state = env.get_state()
        t, c = time.perf_counter(), time.thread_time()
        _, _, terminated, truncated, info = env.step(action)
        rows.append((time.perf_counter() - t, time.thread_time() - c, state))
        if info["sim_unstable"]:
            raise RuntimeError("physics diverged in the threads phase")
    return rows


def threads_phase(repeats: int, steps: int = 40, robot: str = "panda") -> dict:
    """Wall-clock and CPU (``time.thread_time``) medians; on a shared machine the CPU times
    are the steadier, and the ratios use them."""
    env = AssemblyEnv(furniture="square_table", randomness="low", robot=robot)
    spec = env.furniture
    four = {"tabletop_in_corner": True,
            "assembled": {leg: c.name for leg, c in zip(spec.attachable, spec.contacts)}}
    none = {"tabletop_in_corner": True}
    times = {k: {"env": [], "env_cpu": [], "raw_cpu": []} for k in ("four_legs_engaged", "no_legs_engaged")}
    for r in range(repeats):  # alternate, so both see the same machine load
        for name, opts in (("no_legs_engaged", none), ("four_legs_engaged", four)):
            rows = free_arm_rows(env, opts, steps, seed=r)
            if name == "four_legs_engaged":
                assert len(env.sim.assembled_pairs()) == 4, "the four legs came out"
            times[name]["env"] += [dt for dt, _, _ in rows]
            times[name]["env_cpu"] += [c for _, c, _ in rows]
            times[name]["raw_cpu"] += raw_physics_time(env, [s for _, _, s in rows], clock=time.thread_time)
    substeps = env.sim.config.substeps
    env.close()
    out = {}
    for name, t in times.items():
        out[name] = {
            "control_steps": len(t["env"]),
            "env_step_ms_median": round(float(np.median(t["env"])) * 1e3, 3),
            "env_step_cpu_ms_median": round(float(np.median(t["env_cpu"])) * 1e3, 3),
            "mj_step_cpu_us_median": round(float(np.median(t["raw_cpu"])) / substeps * 1e6, 2),
            "control_steps_per_s_no_cameras": round(1.0 / float(np.median(t["env"])), 1),
        }
    a, b = out["four_legs_engaged"], out["no_legs_engaged"]
    out["ratio_four_over_none_env_step_cpu"] = round(a["env_step_cpu_ms_median"] / b["env_step_cpu_ms_median"], 3)
    out["ratio_four_over_none_mj_step_cpu"] = round(a["mj_step_cpu_us_median"] / b["mj_step_cpu_us_median"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--out", default="results/sim_speed.json")
    ap.add_argument("--no-cameras", action="store_true", help="skip the camera episode")
    ap.add_argument("--thread-repeats", type=int, default=6, help="alternations of the threads phase")
    ap.add_argument("--robot", default="panda", help="robot registry name (panda, kinova_gen3)")
    args = ap.parse_args()

    env = AssemblyEnv(furniture="one_leg", randomness="low", robot=args.robot)
    per_phase: dict[str, dict[str, list[float]]] = {}
    successes = []
    for ep in range(args.episodes):
        rows, ok = run_episode(env, seed=ep, record_states=True)
        successes.append(ok)
        raw = raw_physics_time(env, [r[2] for r in rows])
        for (phase, dt, _, cpu), r in zip(rows, raw):
            p = per_phase.setdefault(phase, {"env": [], "raw": [], "cpu": []})
            p["env"].append(dt)
            p["raw"].append(r)
            p["cpu"].append(cpu)
    env.close()

    cam_by_phase: dict[str, list[float]] = {}
    if not args.no_cameras:
        cam_env = AssemblyEnv(furniture="one_leg", randomness="low", cameras=("front", "wrist"), image_size=(240, 320),
                              robot=args.robot)
        cam_rows, _ = run_episode(cam_env, seed=0, record_states=False)
        cam_env.close()
        for phase, dt, _, _ in cam_rows:
            cam_by_phase.setdefault(phase, []).append(dt)
    threads = threads_phase(args.thread_repeats, robot=args.robot)

    substeps = env.sim.config.substeps
    result = {
        "benchmark": "sim_speed",
        "command": "python benchmarks/sim_speed.py " + " ".join(__import__("sys").argv[1:]),
        "qdp_version": qdp.__version__,
        "sim_version": getattr(qdp, "SIM_VERSION", None),
        "mujoco_version": mujoco.__version__,
        "robot": args.robot,
        "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "threads_used": 1},
        "task": "one_leg, hard-coded grasp-insert-screw motion, low randomness",
        "episodes": args.episodes,
        "episodes_assembled": int(sum(successes)),
        "control_hz": env.sim.config.control_hz,
        "physics_timestep_s": env.sim.config.timestep,
        "substeps_per_control_step": substeps,
        "osc_every_physics_steps": env.sim.config.osc_every,
        "phases": {},
    }
    for phase in ("free_motion", "grasping", "screwing"):
        p = per_phase[phase]
        env_med = float(np.median(p["env"]))
        raw_med = float(np.median(p["raw"]))
        cam_med = float(np.median(cam_by_phase[phase])) if phase in cam_by_phase else None
        result["phases"][phase] = {
            "control_steps": len(p["env"]),
            "env_step_ms_median": round(env_med * 1e3, 3),
            "env_step_cpu_ms_median": round(float(np.median(p["cpu"])) * 1e3, 3),
            "mj_step_us_median": round(raw_med / substeps * 1e6, 2),
            "ratio_env_step_over_substeps_x_mj_step": round(float(np.median(np.array(p["env"]) / np.array(p["raw"]))), 3),
            "control_steps_per_s_no_cameras": round(1.0 / env_med, 1),
            "control_steps_per_s_front_wrist_cameras_240x320": round(1.0 / cam_med, 1) if cam_med else None,
        }
    result["threads"] = threads
    write_json_atomic(args.out, result)
    import json

    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
