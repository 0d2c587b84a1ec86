"""Copy the exported models of a policy folder into checkpoints/<name>/ with a manifest.

    python scripts/ship_checkpoints.py --policy runs/qdp_sq --name qdp_cpu_square_table \
        --store data/square_table_med.zarr \
        --collect "qdp collect --furniture square_table --episodes 300 --randomness med --seed 0 --workers 2 --out data/square_table_med.zarr"

Weights are stored in float16 (half the size; the models load them into float32). The manifest
records, per model, the command that trains it, its training step, size and the
SHA-256 of its weights, so a user can reproduce or verify what ships in the repository.

Then make the folder a Hugging Face Hub model repository (model card and config.json, from the
evaluations of these exact weights), as for the shipped models::

    qdp export hub checkpoints/qdp_cpu_square_table --results results/eval/sq5/qdp-shipped.json \
        results/eval/sq5/qdp-shipped-icp.json results/eval/rendered/qdp-shipped-icp.json \
        --notes docs/model_cards/qdp_cpu_square_table.md
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

MODELS = {
    "encoder": "qdp train encoder --store {store} --out {policy} --preset cpu",
    "decoder_stabilize": "qdp train decoder --skill stabilize --store {store} --out {policy} --preset cpu",
    "decoder_grasp": "qdp train decoder --skill grasp --store {store} --out {policy} --preset cpu",
    "decoder_insert": "qdp train decoder --skill insert --store {store} --out {policy} --preset cpu",
    "decoder_screw": "qdp train decoder --skill screw --store {store} --out {policy} --preset cpu",
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="runs/qdp_sq")
    ap.add_argument("--name", default="qdp_cpu_square_table")
    ap.add_argument("--store", default="data/square_table_med.zarr")
    ap.add_argument("--collect", default="qdp collect --furniture square_table --episodes 300 --randomness med "
                                         "--seed 0 --workers 2 --out data/square_table_med.zarr")
    ap.add_argument("--encoder", default=None, metavar="DIR",
                    help="ship DIR/encoder instead of the policy's (e.g. one fine-tuned on on-policy states)")
    ap.add_argument("--encoder-command", default=None,
                    help="the commands that made --encoder (recorded in the manifest)")
    ap.add_argument("--model", action="append", default=[], metavar="NAME=DIR",
                    help="ship DIR/NAME instead of the policy's, e.g. decoder_insert=runs/qdp_sq_held (repeatable)")
    ap.add_argument("--model-command", action="append", default=[], metavar="NAME=COMMAND",
                    help="the command that made a --model (recorded in the manifest; one per --model)")
    a = ap.parse_args()
    if a.encoder and not a.encoder_command:
        ap.error("--encoder needs --encoder-command: the manifest must say how that encoder was made")
    sources, commands = {}, {}
    for flag, items, into in (("--model", a.model, sources), ("--model-command", a.model_command, commands)):
        for item in items:
            name, sep, value = item.partition("=")
            if not sep or name not in MODELS or not value:
                ap.error(f"{flag} {item!r}: expected NAME=VALUE with NAME one of {list(MODELS)}")
            into[name] = value
    if a.encoder:
        sources["encoder"], commands["encoder"] = a.encoder, a.encoder_command
    if set(sources) != set(commands):
        ap.error(f"every --model needs its --model-command: the manifest must say how it was made "
                 f"(models {sorted(sources)}, commands {sorted(commands)})")
    out = Path("checkpoints") / a.name
    manifest = {"collect": a.collect, "models": {}}
    for name, cmd in MODELS.items():
        src = Path(sources.get(name, a.policy)) / name / "model"
        if not (src / "meta.json").is_file():
            print(f"{src} is missing: train it first ({cmd.format(store=a.store, policy=a.policy)})", file=sys.stderr)
            return 2
        dst = out / name
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst)
        # float16 halves the repository's size; loading copies into the float32 modules
        from safetensors.torch import load_file, save_file

        t = load_file(str(dst / "model.safetensors"))
        save_file({k: v.half() if v.is_floating_point() else v for k, v in t.items()}, str(dst / "model.safetensors"))
        w = (dst / "model.safetensors").read_bytes()
        meta = json.loads((dst / "meta.json").read_text())
        command = commands.get(name) or cmd.format(store=a.store, policy=a.policy)
        manifest["models"][name] = {"command": command, "step": meta.get("step"),
                                    "dtype": "float16",
                                    "bytes": len(w), "sha256": hashlib.sha256(w).hexdigest()}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    total = sum(m["bytes"] for m in manifest["models"].values())
    print(f"{out}: {len(MODELS)} models, {total / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
