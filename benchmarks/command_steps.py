"""How far ahead of the tool do the skills command? The basis of the deployment's speed limits.

For every control step of a demonstration store, the distance between the commanded tool target
and the tool's position at that step (mm), and the rotation between the commanded and the
current tool orientation (deg), per skill: median, 99th, 99.9th percentile and maximum. The
safety layer (:mod:`qdp.robot.safety`) limits both per control period; its defaults
(``max_speed`` 0.6 m/s: 60 mm per 0.1 s step, ``max_rot_speed`` 5 rad/s: 28.6 deg per step) lie
above the maximum of the demonstrations, which the learned skills imitate, so that the filter
changes nothing a trained skill does in simulation. On hardware, start lower (docs/deploy.md).

    python benchmarks/command_steps.py --store data/one_leg_med.zarr --out results/deploy/command_steps.json
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from qdp.assembly.skills import SKILL_NAMES
from qdp.assembly.transforms import mat_from_rot6d, quat_to_mat
from qdp.data.store import DemoStore
from qdp.robot.safety import SafetyConfig


def _stats(v: np.ndarray) -> dict:
    return {"n": int(len(v)), "median": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3),
            "p999": round(float(np.percentile(v, 99.9)), 3), "max": round(float(v.max()), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    s = DemoStore(args.store)
    d = s.root["data"]
    a, p, q, qu = d["action"][:], d["ee_pos"][:], d["ee_quat"][:], d["query"][:]
    step = np.linalg.norm(a[:, :3] - p, axis=1) * 1000.0
    Rt = np.stack([mat_from_rot6d(x) for x in a[:, 3:9]])
    Rc = np.stack([quat_to_mat(x) for x in q])
    tr = np.einsum("nij,nij->n", Rc, Rt)  # trace(Rc^T Rt)
    rot = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    skill = qu[:, 0].astype(int)
    cfg = SafetyConfig()
    out = {"store": args.store, "steps": int(len(a)),
           "position_lead_mm": {"all": _stats(step), **{n: _stats(step[skill == k]) for k, n in enumerate(SKILL_NAMES)
                                                          if np.any(skill == k)}},
           "rotation_lead_deg": {"all": _stats(rot), **{n: _stats(rot[skill == k]) for k, n in enumerate(SKILL_NAMES)
                                                         if np.any(skill == k)}},
           "safety_defaults": {"max_step_mm": round(cfg.max_speed * 0.1 * 1000, 1),
                               "max_rot_step_deg": round(float(np.degrees(cfg.max_rot_speed * 0.1)), 2)}}
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: out[k] for k in ("safety_defaults",)} | {"pos_all": out["position_lead_mm"]["all"],
                                                                   "rot_all": out["rotation_lead_deg"]["all"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
