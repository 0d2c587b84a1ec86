"""Episodes per minute of ``qdp collect`` (the scripted expert, one_leg, low randomness) with the
local process pool at 1 and 2 workers and on a local Ray instance of 1 and 2 CPUs (``--ray
local:N``, one actor per CPU), and Ray's overhead per episode (Ray's wall time minus the pool's,
per kept episode, at the same number of workers), written to ``results/scale/ray_collect.json``.

Every run collects the same seeds into a fresh store, so each does the same simulation work.
``collect`` with one worker runs in the main process (no pool: the local path's one-worker case).
The Ray runs start their instance inside ``collect`` (``ray.init`` and the actors' start-up are in
their wall time); ``ray_init_s`` is the start-up of an instance alone, measured apart. Each mode
runs at two sizes (``--episodes 6,18``): the difference gives the steady time per episode (start-up
cancels out) and the intercept the start-up; the speed-ups and Ray's overhead are given both ways.
The load average before and after is recorded: measure on idle cores (``uptime`` under about 1.5)::

    python benchmarks/ray_scale.py --episodes 6,18
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _run(episodes: int, seed: int, workers: int, ray: str | None, tmp: Path) -> dict:
    from qdp.data.collect import CollectConfig, collect

    cfg = CollectConfig(furniture="one_leg", randomness="low", episodes=episodes, seed=seed, workers=workers, ray=ray)
    out = tmp / f"w{workers}_{'ray' if ray else 'pool'}.zarr"
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    s = collect(cfg, out, progress=False)
    wall = time.perf_counter() - t0
    return {"backend": "ray" if ray else ("in-process" if workers == 1 else "pool"), "workers": workers,
            "ray": ray, "episodes_kept": s["kept_this_run"], "episodes_attempted": s["attempted_this_run"],
            "steps": s["steps_this_run"], "wall_s": round(wall, 2),
            "episodes_per_min": round(60.0 * s["kept_this_run"] / wall, 2)}


def _ray_init_s() -> float:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=1, include_dashboard=False, logging_level="WARNING")
    dt = time.perf_counter() - t0
    ray.shutdown()
    return round(dt, 2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", default="6,18", help="kept episodes per run: two sizes, N1,N2 (N1 < N2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/scale/ray_collect.json")
    args = ap.parse_args(argv)
    n1, n2 = (int(x) for x in args.episodes.split(","))
    if not 0 < n1 < n2:
        ap.error("--episodes N1,N2 with 0 < N1 < N2")
    import ray

    load0 = os.getloadavg()
    init_s = _ray_init_s()
    runs = []
    modes = ((False, 1, None), (False, 2, None), (True, 1, "local:1"), (True, 2, "local:2"))
    with tempfile.TemporaryDirectory(prefix="qdp_ray_scale_") as tmp:
        for n in (n1, n2):
            for _, workers, addr in modes:
                r = _run(n, args.seed, workers, addr, Path(tmp) / f"n{n}")
                runs.append(r)
                print(json.dumps(r), flush=True)
    load1 = os.getloadavg()
    by = {(r["backend"] == "ray", r["workers"], r["episodes_kept"]): r for r in runs}
    steady, startup, total = {}, {}, {}
    for is_ray, w, _ in modes:
        a, b = by[(is_ray, w, n1)]["wall_s"], by[(is_ray, w, n2)]["wall_s"]
        per = (b - a) / (n2 - n1)
        key = f"{'ray' if is_ray else 'pool'}_{w}"
        steady[key] = {"s_per_episode": round(per, 3), "episodes_per_min": round(60.0 / per, 2) if per > 0 else None}
        startup[key] = round(a - n1 * per, 2)
        total[key] = by[(is_ray, w, n2)]["episodes_per_min"]

    def ratio(x, y):
        return round(x / y, 3) if x and y else None

    res = {
        "benchmark": "ray_collect",
        "command": f"python benchmarks/ray_scale.py --episodes {n1},{n2} --seed {args.seed}",
        "runs_as": "qdp collect --furniture one_leg --randomness low --episodes N --seed S --workers W [--ray local:W]",
        "episodes_per_run": [n1, n2], "ray_version": ray.__version__, "python": sys.version.split()[0],
        "cpu": _cpu_name(), "cpu_count": os.cpu_count(),
        "load_avg_1_5_15_before": [round(x, 2) for x in load0], "load_avg_1_5_15_after": [round(x, 2) for x in load1],
        "ray_init_s": init_s,
        "steady": steady, "startup_s": startup, f"episodes_per_min_at_{n2}_incl_startup": total,
        "speedup_1_to_2_workers": {
            "pool_steady": ratio(steady["pool_2"]["episodes_per_min"], steady["pool_1"]["episodes_per_min"]),
            "ray_steady": ratio(steady["ray_2"]["episodes_per_min"], steady["ray_1"]["episodes_per_min"]),
            f"pool_at_{n2}_incl_startup": ratio(total["pool_2"], total["pool_1"]),
            f"ray_at_{n2}_incl_startup": ratio(total["ray_2"], total["ray_1"])},
        "ray_overhead_s_per_episode": {
            f"{w}_workers": {
                "steady": round(steady[f"ray_{w}"]["s_per_episode"] - steady[f"pool_{w}"]["s_per_episode"], 3),
                f"at_{n2}_incl_startup": round((by[(True, w, n2)]["wall_s"] - by[(False, w, n2)]["wall_s"]) / n2, 3)}
            for w in (1, 2)},
        "runs": runs,
        "note": "steady = (wall(N2) - wall(N1)) / (N2 - N1): start-up cancels out; startup_s = wall(N1) - N1 * steady. "
                "Ray's wall includes starting the local instance and its actors (ray_init_s alone: the instance's "
                "start-up). One worker without Ray runs in the main process, two in the forkserver pool.",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: res[k] for k in ("steady", "startup_s", "speedup_1_to_2_workers", "ray_overhead_s_per_episode",
                                          "ray_init_s", "load_avg_1_5_15_before")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
