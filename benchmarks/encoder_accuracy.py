"""Accuracy of the query-centric encoder on held-out demonstration episodes, per skill: the
queried part's position error (mm) and rotation error (degrees) and the contact point's position
error (mm), on synthetic clouds (what it was trained on) and on clouds rendered from the
simulator's four depth cameras through the real-rig pipeline (the sim-to-real measure).

Held-out episodes are the validation split of the encoder's own training run, or with
``--all-episodes`` every episode of a store it never trained on — e.g. on-policy states recorded
by ``qdp collect-states`` with seeds of their own, the states the closed loop really meets.
Rotation error in
the rotation-invariant form: for a leg, the angle between the estimated and the true leg axis;
for the tabletop, the in-plane heading error modulo its quarter-turn symmetry. In the quaternion
form: the geodesic angle between the rotations.

    python benchmarks/encoder_accuracy.py --policy runs/qdp_cpu --store data/one_leg_med.zarr \
        --out results/encoder_accuracy_one_leg_med.json
    python benchmarks/encoder_accuracy.py --policy runs/qdp_sq --store data/onpolicy_sq_test.zarr \
        --all-episodes --rendered-samples 0 --out results/onpolicy/encoder_accuracy_base.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

SKILLS = ["stabilize", "grasp", "insert", "screw"]


def rot_error_deg(spec, part: int, est: np.ndarray, true: np.ndarray, mode: str) -> float:
    from qdp.assembly.furniture import PartKind
    from qdp.assembly.transforms import quat_to_mat, rotation_angle
    from qdp.policies.qdp.states import swing_axis

    if mode == "quat":
        return float(np.degrees(rotation_angle(quat_to_mat(est).T @ quat_to_mat(true))))
    if spec.parts[part].kind == PartKind.TABLETOP:
        n = spec.parts[part].symmetry
        d = np.arctan2(est[1] * true[0] - est[0] * true[1], est[0] * true[0] + est[1] * true[1]) / n
        return float(abs(np.degrees(d)))
    a, b = swing_axis(est), swing_axis(true)
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1))))


def stats(x: list[float]) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return {}
    return {"median": round(float(np.median(x)), 2), "mean": round(float(x.mean()), 2),
            "p90": round(float(np.percentile(x, 90)), 2), "n": int(len(x))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="runs/qdp_cpu", help="folder holding encoder/")
    ap.add_argument("--store", default="data/one_leg_med.zarr")
    ap.add_argument("--samples", type=int, default=200, help="synthetic-cloud samples per skill")
    ap.add_argument("--rendered-samples", type=int, default=25, help="rendered-cloud samples per skill")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--all-episodes", action="store_true",
                    help="sample every episode of --store (a store the encoder never trained on, e.g. on-policy "
                         "states of qdp collect-states with other seeds), not the run's validation split")
    ap.add_argument("--within", type=float, default=None, metavar="B",
                    help="only steps whose normalised targets lie within [-B, B] of the encoder's range (on-policy "
                         "states: leave out a lifted tabletop or a fallen leg, far outside the demonstrations)")
    ap.add_argument("--refine", action="store_true",
                    help="also measure the estimates after the model-based refinement (qdp.policies.qdp.refine)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)

    from qdp.data.sampler import segments, split_episodes
    from qdp.data.store import DemoStore
    from qdp.perception.rendered import RenderedCloud
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.qdp.datasets import store_furniture
    from qdp.policies.registry import load_model
    from qdp.policies.qdp.states import ee_state, queried_targets
    from qdp.sim.env import AssemblyEnv

    enc = load_model(Path(a.policy) / "encoder")
    run_cfg = json.loads((Path(a.policy) / "encoder" / "config.json").read_text())
    tcfg = run_cfg["train"]
    mode = enc.cfg.rotation
    store = DemoStore(a.store)
    spec = store_furniture(store)
    held = np.ones(store.n_episodes, bool) if a.all_episodes else \
        split_episodes(store.n_episodes, tcfg["val_ratio"], tcfg["seed"])
    q = store.step_array("query").astype(np.int64)
    arr = {k: store.step_array(k) for k in ("part_poses", "contact_poses", "ee_pos", "ee_quat", "gripper_width",
                                            "sim_state")}
    inside = np.ones(len(q), bool)
    if a.within is not None:
        from qdp.policies.qdp.datasets import within_range

        tg_all = queried_targets(spec, q, arr["part_poses"], arr["contact_poses"], mode)
        inside = within_range(tg_all, arr["ee_pos"], enc.normalizers["target"], a.within, enc.cfg.frame)
    rng = np.random.default_rng(a.seed)
    synth = SyntheticCloud(spec, n_points=enc.cfg.n_points, table=enc.cfg.table, seed=a.seed + 1)
    env = AssemblyEnv(furniture=spec.name)
    env.reset(seed=0)
    rend = RenderedCloud(env, n_points=enc.cfg.n_points, remove_plane=not enc.cfg.table)
    refiner = None
    if a.refine:
        from qdp.policies.qdp.refine import GeometricRefiner

        refiner = GeometricRefiner(spec, mode)
    t_refine = []
    out = {"command": "python benchmarks/encoder_accuracy.py " + " ".join(sys.argv[1:]), "store": a.store,
           "held_out_episodes": int(held.sum()), "all_episodes": bool(a.all_episodes), "within": a.within,
           "steps_within": int(inside.sum()), "steps": int(len(inside)), "rotation": mode, "n_points": enc.cfg.n_points, "per_skill": {}}
    t0 = time.perf_counter()
    for sk_id, sk in enumerate(SKILLS):
        segs = segments(store.episode_ends, q[:, 0], sk_id, None, held)
        if len(segs) == 0:
            out["per_skill"][sk] = {}
            continue
        steps = np.concatenate([np.arange(s, e) for s, e in segs])
        steps = steps[inside[steps]]
        row = {}
        for source, n in (("synthetic", a.samples), ("rendered", a.rendered_samples)):
            pick = rng.choice(steps, size=min(n, len(steps)), replace=False)
            errs = {"part_pos_mm": [], "part_rot_deg": [], "contact_pos_mm": []}
            if refiner is not None:
                errs.update({"refined_part_pos_mm": [], "refined_part_rot_deg": [], "refined_contact_pos_mm": []})
            for t in pick:
                w = max(float(arr["gripper_width"][t, 0]), 0.0)
                if source == "synthetic":
                    pts = synth.compose(arr["part_poses"][t], arr["ee_pos"][t], arr["ee_quat"][t], w, rng=rng).points
                else:
                    env.set_state(arr["sim_state"][t])
                    pts = rend.cloud().points
                ee = ee_state(arr["ee_pos"][t], arr["ee_quat"][t], np.array([w]))
                est = enc.estimate(torch.from_numpy(np.asarray(pts, np.float32))[None],
                                   torch.as_tensor(ee, dtype=torch.float32)[None], torch.as_tensor(q[t])[None])
                tg = queried_targets(spec, q[t], arr["part_poses"][t], arr["contact_poses"][t], mode)
                if refiner is not None:
                    t1 = time.perf_counter()
                    ref, _ = refiner.refine(torch.from_numpy(np.asarray(pts, np.float32))[None],
                                            torch.as_tensor(arr["ee_pos"][t])[None], torch.as_tensor(arr["ee_quat"][t])[None],
                                            torch.tensor([w]), torch.as_tensor(q[t])[None], est)
                    t_refine.append(time.perf_counter() - t1)
                    ref = {k: v[0].numpy().astype(np.float64) for k, v in ref.items()}
                    errs["refined_part_pos_mm"].append(1000 * np.linalg.norm(ref["part_pos"] - tg["part_pos"]))
                    errs["refined_part_rot_deg"].append(rot_error_deg(spec, int(q[t, 1]), ref["part_rot"], tg["part_rot"], mode))
                    if q[t, 2] >= 0:
                        errs["refined_contact_pos_mm"].append(1000 * np.linalg.norm(ref["contact_pos"] - tg["contact_pos"]))
                est = {k: v[0].numpy().astype(np.float64) for k, v in est.items()}
                errs["part_pos_mm"].append(1000 * np.linalg.norm(est["part_pos"] - tg["part_pos"]))
                errs["part_rot_deg"].append(rot_error_deg(spec, int(q[t, 1]), est["part_rot"], tg["part_rot"], mode))
                if q[t, 2] >= 0:
                    errs["contact_pos_mm"].append(1000 * np.linalg.norm(est["contact_pos"] - tg["contact_pos"]))
            row[source] = {k: stats(v) for k, v in errs.items()}
        out["per_skill"][sk] = row
        print(sk, json.dumps(row))
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    if t_refine:
        out["refine_ms_batch1_median"] = round(1000 * float(np.median(t_refine)), 2)
    env.close()
    if a.out:
        from qdp.common.files import write_json_atomic

        write_json_atomic(a.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
