"""Training throughput of the one training loop on this machine: samples/s (all processes) and, with
CUDA, peak GPU memory of a short run of a preset's model (default: the ``paper`` preset's grasp
decoder, U-Net (256, 512, 1024), batch 256) through :func:`qdp.training.loop.train` itself (data
loading, DDP, EMA, logging included), written to ``results/scale/train_<cpu|gpu>.json``.

The rate is the steady one: from the per-step metrics (``log_every=1``), the steps after the first
``--warmup`` are timed, so start-up, the final validation, checkpoint and export are left out.
Validation is cut to one batch. Run it single-process, or under a launcher (one process per GPU;
rank 0 writes the file and reports its own GPU's memory)::

    python benchmarks/train_scale.py --steps 4 --warmup 1 --threads 2                    # CPU baseline
    python benchmarks/train_scale.py --steps 50 --warmup 10                              # one GPU
    python benchmarks/train_scale.py --steps 50 --warmup 10 --mixed-precision bf16       # one GPU, bf16
    accelerate launch --multi_gpu --num_processes 4 benchmarks/train_scale.py --steps 50 --warmup 10
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def steady_rate(lines: list[dict], warmup: int, per_step: int) -> tuple[float, float]:
    """``(samples/s, s/step)`` over the steps after ``warmup``, from the loop's cumulative
    ``samples_per_s`` of each step (``t_k = k * per_step / rate_k`` since the loop started)."""
    tr = [x for x in lines if x["split"] == "train"]
    t = {x["step"]: x["step"] * per_step / x["samples_per_s"] for x in tr}
    last = max(t)
    first = warmup if warmup in t and warmup < last else min(t)
    n = last - first
    if n <= 0:
        raise ValueError("need at least one timed step after the warm-up: raise --steps")
    dt = t[last] - (t[first] if first in t else 0.0)
    return n * per_step / dt, dt / n


def main(argv=None) -> int:
    from qdp.policies.qdp.config import get_preset, override
    from qdp.policies.qdp.train import train_decoder, train_encoder
    from qdp.training.loop import launched_processes, process_rank

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="decoder", choices=["decoder", "encoder"])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--skill", default="grasp", help="the decoder's skill (default grasp)")
    ap.add_argument("--store", default="data/one_leg_med.zarr")
    ap.add_argument("--steps", type=int, default=None, help="optimiser steps (default: 4 on CPU, 50 on GPU)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed first steps (default: 1 on CPU, 10 on GPU)")
    ap.add_argument("--batch-size", type=int, default=None, help="per process (default: the preset's)")
    ap.add_argument("--grad-accum", type=int, default=None)
    ap.add_argument("--mixed-precision", default=None, choices=["no", "bf16", "fp16"])
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    ap.add_argument("--workers", type=int, default=None, help="data-loader workers (default: the preset's)")
    ap.add_argument("--out", default=None, help="default results/scale/train_<cpu|gpu>.json")
    args = ap.parse_args(argv)

    cuda = torch.cuda.is_available()
    kind = "gpu" if cuda else "cpu"
    steps = args.steps or (50 if cuda else 4)
    warmup = args.warmup if args.warmup is not None else (10 if cuda else 1)
    p = get_preset(args.preset)
    base = p.decoder_train_for(args.skill) if args.model == "decoder" else p.encoder_train
    tcfg = override(base, steps=steps, log_every=1, val_every=steps, val_batches=1, checkpoint_every=steps,
                    batch_size=args.batch_size, grad_accum=args.grad_accum, mixed_precision=args.mixed_precision,
                    threads=args.threads, num_workers=args.workers, warmup_steps=min(base.warmup_steps, steps))
    if args.threads is None and not cuda:
        tcfg = override(tcfg, threads=torch.get_num_threads())
    rank, world = process_rank(), launched_processes()
    tmp = Path(tempfile.mkdtemp(prefix="train_scale_")) if world == 1 else Path(".train_scale_run")
    run = tmp / args.model
    load0 = os.getloadavg()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    try:
        if args.model == "decoder":
            res = train_decoder(args.store, args.skill, run, p.decoder_for(args.skill), tcfg, resume=False,
                                progress=False)
        else:
            res = train_encoder(args.store, run, p.encoder, tcfg, resume=False, progress=False)
        total = time.perf_counter() - t0
        if rank != 0:
            return 0
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        per_step = tcfg.batch_size * tcfg.grad_accum * world
        rate, step_s = steady_rate(lines, warmup, per_step)
        from qdp.training.checkpoint import load_tensors

        params = sum(t.numel() for t in load_tensors(run / "model").values())
        try:
            from importlib.metadata import version

            acc_version = version("accelerate")
        except Exception:
            acc_version = None
        rec = {
            "command": "python " + " ".join([sys.argv[0], *sys.argv[1:]]) if argv is None else argv,
            "device": torch.cuda.get_device_name(0) if cuda else _cpu_name(),
            "kind": kind, "torch": torch.__version__, "accelerate": acc_version,
            "cpu_count": os.cpu_count(), "load_avg_at_start": [round(x, 2) for x in load0],
            "threads_per_process": torch.get_num_threads(),
            "model": f"{args.preset} {args.model}" + (f" ({args.skill})" if args.model == "decoder" else ""),
            "params_M": round(params / 1e6, 3),
            "processes": world, "batch_per_process": tcfg.batch_size, "grad_accum": tcfg.grad_accum,
            "effective_batch": per_step, "mixed_precision": tcfg.mixed_precision,
            "steps": steps, "timed_steps": steps - warmup, "step_s": round(step_s, 4),
            "samples_per_s": round(rate, 2),
            "loop_samples_per_s_with_startup": round(res.samples_per_s, 2), "wall_s": round(total, 1),
            "final_loss": res.final_train.get("loss"),
        }
        if cuda:
            rec["peak_gpu_memory_allocated_GiB"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
            rec["peak_gpu_memory_reserved_GiB"] = round(torch.cuda.max_memory_reserved() / 2**30, 3)
        out = Path(args.out or f"results/scale/train_{kind}.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rec, indent=1) + "\n")
        print(json.dumps(rec, indent=1))
    finally:
        if rank == 0:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
