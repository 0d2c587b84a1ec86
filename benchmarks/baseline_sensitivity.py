"""Do BC and DP3 see the leg they grasp? Move it in their cloud and watch their chunk.

For grasp windows of a demonstration store (the hand on its way to the leg: 15-30 % into the
skill), the queried leg is moved by ``--shift`` metres along x and along y and the cloud composed
again with the same draws. A policy that localises the leg moves its chunk's positions with it (a
grasp heads for the leg); one that ignores the cloud does not. Reported per model: the mean shift
of the executed chunk positions (mm) along the leg's move, and the relative change of the point
feature. For reference, QDP's encoder (``--qdp-encoder``) on the same clouds: the shift of its
estimate of the leg's position (mm). Privileged by construction (it edits the simulator's poses):
a diagnostic, not part of any loop.

    python benchmarks/baseline_sensitivity.py --store data/one_leg_med.zarr \\
        --model bc=runs/base_ol/bc --model dp3=runs/base_ol/dp3 \\
        --qdp-encoder checkpoints/qdp_cpu_square_table/encoder --out results/baselines/sensitivity.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch


def _clouds(ds, comp, i: int, part: int, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses = ds.part_poses[i]
    moved = poses.copy()
    moved[part, :3] += shift
    a = comp.compose(poses, ds.ee_pos[i], ds.ee_quat[i], float(ds.width[i]), rng=np.random.default_rng(i))
    b = comp.compose(moved, ds.ee_pos[i], ds.ee_quat[i], float(ds.width[i]), rng=np.random.default_rng(i))
    return np.asarray(a.points, np.float32), np.asarray(b.points, np.float32)


def main() -> int:
    from qdp.assembly.skills import NO_CONTACT, Skill
    from qdp.data.store import DemoStore
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.cloud_data import CloudChunkDataset
    from qdp.policies.qdp.datasets import store_furniture
    from qdp.policies.qdp.states import EE_DIM
    from qdp.policies.registry import load_model
    from qdp.common.files import write_json_atomic

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="data/one_leg_med.zarr")
    ap.add_argument("--model", action="append", default=[], metavar="NAME=DIR",
                    help="a BC or DP3 model folder (a run folder, model folder or checkpoints/step_N)")
    ap.add_argument("--qdp-encoder", default=None, metavar="DIR", help="QDP's encoder, for reference")
    ap.add_argument("--windows", type=int, default=100)
    ap.add_argument("--shift", type=float, default=0.03, help="metres the leg is moved")
    ap.add_argument("--out", default="results/baselines/sensitivity.json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    store = DemoStore(a.store)
    spec = store_furniture(store)
    rows: dict = {}
    shifts = {"x": np.array([a.shift, 0.0, 0.0]), "y": np.array([0.0, a.shift, 0.0])}

    def windows(n_points: int, horizon: int, n_obs: int, n_act: int):
        comp = SyntheticCloud(spec, n_points=n_points, table=False)
        ds = CloudChunkDataset(store, comp, skills=["grasp"], horizon=horizon, n_obs_steps=n_obs, n_action_steps=n_act)
        pick = np.flatnonzero((ds.progress > 0.15) & (ds.progress < 0.3))
        pick = pick[np.linspace(0, len(pick) - 1, min(a.windows, len(pick))).astype(int)]
        return comp, ds, pick

    for spec_arg in a.model:
        name, _, path = spec_arg.partition("=")
        model = load_model(path)
        cfg = model.cfg
        comp, ds, pick = windows(cfg.n_points, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
        enc = model.net.pointnet if model.kind == "bc" else model.net["points"]
        s, k = cfg.n_obs_steps - 1, cfg.n_action_steps
        out = {"kind": model.kind, "path": path, "windows": int(len(pick))}
        for axis, d in shifts.items():
            moves, feats = [], []
            for i in pick:
                p0, p1 = _clouds(ds, comp, int(i), int(ds.held_part[i]), d)
                pts = torch.from_numpy(np.stack([p0, p1]))
                ag = torch.from_numpy(np.repeat(ds.agent[i][None], 2, axis=0)).float()
                with torch.no_grad():
                    ch = model.predict(pts, ag, generator=torch.Generator().manual_seed(0)).numpy()
                    # the same noise for both: DDIM from one generator draws per batch row; compare
                    # against a second pass of the unmoved cloud to remove the sampling noise
                    ch0 = model.predict(pts[:1].repeat(2, 1, 1), ag, generator=torch.Generator().manual_seed(0)).numpy()
                    f = enc(model.normalizers["points"].normalize(pts))
                delta = (ch[1] - ch0[1])[s:s + k, :3].mean(0)
                moves.append(float(delta @ d / np.linalg.norm(d)) * 1000)
                feats.append(float((f[1] - f[0]).norm() / f[0].norm()))
            out[f"chunk_shift_mm_{axis}"] = {"median": round(float(np.median(moves)), 3),
                                             "mean": round(float(np.mean(moves)), 3)}
            out[f"feature_change_{axis}"] = round(float(np.median(feats)), 4)
        rows[name] = out
        print(name, json.dumps(out), flush=True)

    if a.qdp_encoder:
        enc = load_model(a.qdp_encoder, "qdp-encoder")
        comp, ds, pick = windows(enc.cfg.n_points, 4, 2, 3)
        out = {"kind": "qdp-encoder", "path": a.qdp_encoder, "windows": int(len(pick))}
        for axis, d in shifts.items():
            moves = []
            for i in pick:
                p0, p1 = _clouds(ds, comp, int(i), int(ds.held_part[i]), d)
                ee = torch.from_numpy(np.repeat(ds.agent[i][-1:, :EE_DIM], 2, axis=0)).float()
                q = torch.tensor([[int(Skill.GRASP), int(ds.held_part[i]), NO_CONTACT]] * 2)
                with torch.no_grad():
                    est = enc.estimate(torch.from_numpy(np.stack([p0, p1])), ee, q)["part_pos"].numpy()
                moves.append(float((est[1] - est[0]) @ d / np.linalg.norm(d)) * 1000)
            out[f"estimate_shift_mm_{axis}"] = {"median": round(float(np.median(moves)), 3),
                                                "mean": round(float(np.mean(moves)), 3)}
        rows["qdp_encoder"] = out
        print("qdp_encoder", json.dumps(out), flush=True)

    write_json_atomic(a.out, {"schema": "qdp-baseline-sensitivity", "schema_version": 1,
                              "command": "python benchmarks/baseline_sensitivity.py " + " ".join(sys.argv[1:]),
                              "store": a.store, "shift_m": a.shift, "rows": rows,
                              "wall_time_s": round(time.perf_counter() - t0, 1)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
