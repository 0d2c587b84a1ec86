"""Speed of QDP's low level on this machine: inference latency per action chunk (cloud composition
+ encoder + DDIM decoder) at batch 1 and batched across environments, and training throughput
(samples/s of one optimiser step on a batch of the preset's size) for every preset.

`jit_*` fields time the decoder traced and frozen by TorchScript (`qdp eval --jit`).
`refine_ms` / `refine_tracked_ms` time the model-based refinement of the estimates (`qdp eval
--pose-refine icp`) from scratch (a query's first step) and tracked from the previous step's fit;
`chunk_ms_refined` adds the tracked refinement to the chunk.

`plain_*` fields time the decoder on the plain PyTorch path (nn.Conv1d, FiLM per block and step) in
the same run, so the gain of our inference shortcuts is a ratio measured on one machine at one time.

Models are freshly initialised from the preset configs (speed does not depend on the weights), so
the benchmark needs no trained checkpoint. Medians of repeated timings.

    python benchmarks/lowlevel_speed.py --out results/lowlevel_speed.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch


def _median_ms(fn, reps: int, warm: int = 2) -> float:
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1000


def build(preset: str):
    from qdp.assembly.furniture import get_furniture
    from qdp.models import Normalizer
    from qdp.policies.qdp.config import get_preset
    from qdp.policies.qdp.decoder import SkillDecoder, feature_dim
    from qdp.policies.qdp.encoder import QueryCentricEncoder
    from qdp.policies.qdp.states import rot_dim

    p = get_preset(preset)
    spec = get_furniture("square_table")
    r = rot_dim(p.encoder.rotation)
    nz = {"points": Normalizer([0.3, -0.3, 0.0], [0.8, 0.3, 0.4]), "ee": Normalizer(-np.ones(10), np.ones(10)),
          "target": Normalizer(-np.ones(6 + r), np.ones(6 + r))}
    enc = QueryCentricEncoder(p.encoder, 4, spec.n_parts, spec.n_contacts, nz).eval()
    cd = feature_dim(p.decoder)
    dec = SkillDecoder(p.decoder, 2, {"cond": Normalizer(-np.ones(cd), np.ones(cd)),
                                      "action": Normalizer(-np.ones(10), np.ones(10))}).eval()
    return p, spec, enc, dec


def plain_sample(dec, cond):
    """The decoder's DDIM loop on the plain PyTorch path: ``nn.Conv1d``'s own convolution and each
    block's FiLM layer run per denoising step (what our two inference shortcuts replace)."""
    from qdp.models.diffusion import ddim_sample
    from qdp.models.unet1d import Conv1d
    from qdp.policies.qdp.decoder import ACTION_DIM, features

    g = dec._global_cond(features(dec.cfg, cond)[0])
    Conv1d.im2col = False
    try:
        return ddim_sample(lambda x, t: dec.net(x, t, g), (cond.shape[0], dec.cfg.horizon, ACTION_DIM),
                           dec.sample_scheduler, dec.cfg.inference_steps, cond)
    finally:
        Conv1d.im2col = True


def scene():
    """Part poses, the tool pose and opening of a seeded one_leg reset (a real scene for the
    refinement, whose cost depends on how many points lie near the parts)."""
    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture="square_table")
    obs, _ = env.reset(seed=0)
    env.close()
    r = obs["robot"]
    return obs["parts"], r["ee_pos"], r["ee_quat"], float(np.asarray(r["gripper_width"]).reshape(-1)[0])


def refine_ms(spec, rotation, pts, ee_pos, ee_quat, width, q, est, reps) -> tuple[float, float]:
    """Median ms of the model-based refinement (qdp.policies.qdp.refine) from scratch and
    tracked from the previous step's fit (what the runtime does after a query's first step)."""
    from qdp.policies.qdp.refine import GeometricRefiner

    ref = GeometricRefiner(spec, rotation)
    B = pts.shape[0]
    args = (pts, torch.as_tensor(ee_pos).expand(B, 3), torch.as_tensor(ee_quat).expand(B, 4), torch.full((B,), width), q, est)
    _, info = ref.refine(*args)
    return _median_ms(lambda: ref.refine(*args), reps), _median_ms(lambda: ref.refine(*args, prior=info), reps)


def inference(preset: str, batches: list[int], reps: int, steps_list: list[int] = ()) -> dict:
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.qdp.states import queried_targets

    p, spec, enc, dec = build(preset)
    sc = SyntheticCloud(spec, n_points=p.encoder.n_points)
    rng = np.random.default_rng(0)
    poses, ee_pos, ee_quat, width = scene()
    out = {"n_points": p.encoder.n_points, "inference_steps": p.decoder.inference_steps, "batches": {}}
    for B in batches:
        q = torch.tensor([[2, 1, 0]] * B)
        ee = torch.zeros(B, 10)
        cond = torch.zeros(B, p.decoder.n_obs_steps, dec.cond_dim)

        def compose():
            return np.stack([sc.compose(poses, ee_pos, ee_quat, width, rng=rng).points for _ in range(B)])

        pts = torch.from_numpy(compose())
        t_cloud = _median_ms(compose, reps)
        with torch.inference_mode():
            t_enc = _median_ms(lambda: enc.estimate(pts, ee, q), reps)
            t_dec = _median_ms(lambda: dec.sample(cond), reps)
            by_steps = {k: _median_ms(lambda: dec.sample(cond, steps=k), reps) for k in steps_list}
            t_plain = _median_ms(lambda: plain_sample(dec, cond), reps)
            dec.use_jit(True)
            t_jit = _median_ms(lambda: dec.sample(cond), reps)
            dec.use_jit(False)
        # the refinement starts from estimates 4 mm off the true insert states
        tg = queried_targets(spec, q.numpy(), np.repeat(poses[None], B, 0), np.zeros((B, spec.n_contacts, 7)),
                             p.encoder.rotation)
        from qdp.assembly.transforms import quat_to_mat

        top = poses[spec.part_id("tabletop")]
        hole = top[:3] + quat_to_mat(top[3:]) @ spec.contact_mouth(0)
        est = {"part_pos": torch.tensor(tg["part_pos"] + 0.004, dtype=torch.float32),
               "part_rot": torch.tensor(tg["part_rot"], dtype=torch.float32),
               "contact_pos": torch.tensor(np.tile(hole + 0.004, (B, 1)), dtype=torch.float32)}
        t_ref, t_track = refine_ms(spec, p.encoder.rotation, pts, ee_pos, ee_quat, width, q, est, reps)
        total = t_cloud + t_enc + t_dec
        row = {"cloud_ms": round(t_cloud, 2), "encoder_ms": round(t_enc, 2),
               "decoder_ms": round(t_dec, 2), "chunk_ms": round(total, 2),
               "chunk_ms_per_env": round(total / B, 2),
               "plain_decoder_ms": round(t_plain, 2), "plain_chunk_ms": round(t_cloud + t_enc + t_plain, 2),
               "jit_decoder_ms": round(t_jit, 2), "jit_chunk_ms": round(t_cloud + t_enc + t_jit, 2),
               "jit_chunk_ms_per_env": round((t_cloud + t_enc + t_jit) / B, 2),
               "refine_ms": round(t_ref, 2), "refine_tracked_ms": round(t_track, 2),
               "chunk_ms_refined": round(total + t_track, 2), "chunk_ms_refined_per_env": round((total + t_track) / B, 2)}
        if by_steps:
            row["by_inference_steps"] = {
                str(k): {"decoder_ms": round(ms, 2), "chunk_ms": round(t_cloud + t_enc + ms, 2),
                         "chunk_ms_per_env": round((t_cloud + t_enc + ms) / B, 2)} for k, ms in by_steps.items()}
        out["batches"][str(B)] = row
    return out


def training(preset: str, reps: int, max_batch: int | None) -> dict:
    p, spec, enc, dec = build(preset)
    out = {}
    for name, model, tcfg in (("encoder", enc, p.encoder_train), ("decoder", dec, p.decoder_train)):
        B = min(tcfg.batch_size, max_batch or tcfg.batch_size)
        model.train()
        if name == "encoder":
            batch = {"points": torch.rand(B, p.encoder.n_points, 3), "ee": torch.rand(B, 10),
                     "query": torch.tensor([[2, 1, 0]] * B), "part_pos": torch.rand(B, 3),
                     "part_rot": torch.rand(B, model.rot_dim), "contact_pos": torch.rand(B, 3),
                     "contact_mask": torch.ones(B)}
        else:
            batch = {"cond": torch.rand(B, p.decoder.n_obs_steps, model.cond_dim),
                     "action": torch.rand(B, p.decoder.horizon, 10)}
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step():
            loss, _ = model.compute_loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()

        ms = _median_ms(step, reps, warm=1)
        out[name] = {"batch_size": B, "preset_batch_size": tcfg.batch_size, "step_ms": round(ms, 1),
                     "samples_per_s": round(B / ms * 1000, 1),
                     "params_M": round(sum(x.numel() for x in model.parameters()) / 1e6, 3)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batches", default="1,5,10")
    ap.add_argument("--inference-steps", default="",
                    help="also time the decoder at these DDIM step counts (e.g. 4,6), as qdp eval --inference-steps")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--train-reps", type=int, default=5)
    ap.add_argument("--paper-max-batch", type=int, default=64,
                    help="cap the paper preset's training batch on CPU (its 256 is sized for a GPU)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    res = {"command": "python benchmarks/lowlevel_speed.py " + " ".join(sys.argv[1:]), "cpu_count": os.cpu_count(),
           "torch": torch.__version__, "device": "cpu", "results": {}}
    for preset in a.presets.split(","):
        for th in [int(t) for t in a.threads.split(",")]:
            torch.set_num_threads(th)
            key = f"{preset}/threads={th}"
            res["results"][key] = {
                "inference": inference(preset, [int(b) for b in a.batches.split(",")], a.reps,
                                       [int(k) for k in a.inference_steps.split(",") if k]),
                "training": training(preset, a.train_reps, a.paper_max_batch if preset == "paper" else None),
            }
            print(key, res["results"][key])
    if a.out:
        from qdp.common.files import write_json_atomic

        write_json_atomic(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
