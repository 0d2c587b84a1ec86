"""A policy folder as a Hugging Face Hub model repository: a model card and a config beside the weights.

``qdp export hub FOLDER --results R.json ...`` writes, into a folder of qdp models
(``encoder/``, ``decoder_<skill>/``, each ``meta.json`` + ``model.safetensors``, as ``qdp train``
exports them and ``scripts/ship_checkpoints.py`` ships them):

- ``config.json``: the folder's format, furniture and, per model, its kind, skill, training step,
  configuration, weights file and the weights' checksum (:func:`qdp.evaluation.provenance.model_checksum`,
  the one the results' provenance records);
- ``README.md``: the model card, with the Hub's YAML metadata (``library_name: qdp``, licence,
  tags), what the models are, how to load them, the commands that trained them (the folder's
  ``manifest.json`` when it has one) and a results table made from ``qdp eval`` results files.

A results file is accepted only when its provenance names exactly these weights (every model's
checksum equal to the folder's): a card never shows figures made by other models. The folder is
then uploaded as it is (``huggingface-cli upload USER/NAME FOLDER``; qdp itself never contacts a
hub), and read back by ``--policy-dir`` / :func:`qdp.policies.qdp.runtime.load_qdp` unchanged: the
loaders read only ``meta.json`` and the weights.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import qdp
from qdp.evaluation.provenance import model_checksum, weights_files

CARD = "README.md"
CONFIG = "config.json"
FORMAT = "qdp-policy-folder"
FORMAT_VERSION = 1
TAGS = ("robotics", "diffusion-policy", "point-cloud", "furniture-assembly", "mujoco", "qdp")


class ModelCardError(ValueError):
    """A folder or results file that cannot make a card: the message says what and what to do."""


def _models(folder: Path) -> dict[str, Path]:
    """``{name: folder}`` of the qdp models directly under ``folder`` (``meta.json`` + weights)."""
    if not folder.is_dir():
        raise ModelCardError(f"{folder}: not a folder; give a folder of qdp models (encoder/, decoder_<skill>/)")
    out = {}
    for d in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = weights_files(d)
        if len(files) == 2:
            out[d.name] = d
    if not out:
        raise ModelCardError(f"{folder} holds no qdp model (a sub-folder with meta.json and model.safetensors); "
                             "export one with qdp train, or ship one with scripts/ship_checkpoints.py")
    return out


def _meta(d: Path) -> dict:
    f = weights_files(d)[0]
    try:
        meta = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelCardError(f"{f}: not a readable model meta.json ({e}); re-export the model") from None
    if not str(meta.get("kind", "")).startswith("qdp-"):
        raise ModelCardError(f"{f}: kind {meta.get('kind')!r} is not a qdp model's")
    return meta


def folder_config(folder: str | Path) -> dict:
    """The ``config.json`` of a policy folder (see the module docstring)."""
    folder = Path(folder)
    models = {}
    furniture = set()
    for name, d in _models(folder).items():
        meta = _meta(d)
        furniture.add(meta.get("furniture"))
        w = weights_files(d)[1]
        models[name] = {"kind": meta["kind"], "skill": meta.get("skill_name"), "step": meta.get("step"),
                        "config": meta.get("config"), "weights": str(w.relative_to(folder)),
                        "bytes": w.stat().st_size, "sha256": model_checksum(d),
                        "trained_on": {"store": meta.get("store"), "episodes": meta.get("store_episodes"),
                                       "cloud": meta.get("cloud", "synthetic"),
                                       "extra_stores": [s.get("store") for s in meta.get("extra_stores") or []]}}
    return {"library_name": "qdp", "format": FORMAT, "format_version": FORMAT_VERSION, "qdp_version": qdp.__version__,
            "furniture": sorted(f for f in furniture if f), "models": models}


def _read_result(path: Path, checksums: dict[str, str]) -> dict:
    try:
        res = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelCardError(f"{path}: not a readable results JSON ({e}); give the --out file of qdp eval") from None
    if not isinstance(res, dict) or res.get("schema") != "qdp-eval":
        raise ModelCardError(f"{path}: not a qdp eval results file (schema {res.get('schema') if isinstance(res, dict) else None!r})")
    theirs = {n: m.get("sha256") for n, m in ((res.get("provenance") or {}).get("models") or {}).items()}
    if not theirs:
        raise ModelCardError(f"{path} records no models' checksums (provenance): re-run the evaluation with this qdp")
    wrong = sorted(n for n in theirs if checksums.get(n) != theirs[n])
    missing = sorted(set(checksums) - set(theirs))
    if wrong or missing:
        raise ModelCardError(f"{path} was not made by this folder's weights (models {wrong or missing} differ); "
                             "a card shows only the figures of the models it describes")
    return res


def _pct(m: dict | None) -> str:
    if not m or m.get("mean") is None:  # a skill no episode reached
        return "–"
    s = f"{m['mean']:.2f}"
    return s + (f" ± {m['std']:.2f}" if m.get("std") is not None and len(m.get("per_repetition") or []) > 1 else "")


def _eval_command(res: dict, folder: str) -> str:
    c = res.get("config") or {}
    parts = ["qdp eval --policy", str(res.get("policy", "qdp")), "--policy-dir", folder,
             "--furniture", str(res.get("furniture")), "--randomness", str(res.get("randomness")),
             "--rollouts", str(res.get("rollouts")), "--repetitions", str(res.get("repetitions")),
             "--seed", str(c.get("seed", 20000)), "--cloud", str(res.get("cloud", c.get("cloud", "synthetic"))),
             "--pose-refine", str(c.get("pose_refine") or "none")]
    if res.get("breakdown"):
        parts += ["--breakdown", str(res["breakdown"])]
    return " ".join(parts)


def results_table(results: list[dict], folder: str) -> str:
    """Markdown: one row per results file (per-skill success, whole task) and its command."""
    skills = ("stabilize", "grasp", "insert", "screw")
    lines = ["| evaluation | furniture, randomness | cloud | roll-outs | " + " | ".join(skills) + " | task |",
             "|---|---|---|---|" + "---|" * len(skills) + "---|"]
    cmds = []
    for k, r in enumerate(results, 1):
        ps = r.get("per_skill") or {}
        lines.append(f"| {r.get('label') or r.get('name')} [{k}] | {r.get('furniture')}, {r.get('randomness')} | "
                     f"{r.get('cloud', 'synthetic')} | {r.get('repetitions')} × {r.get('rollouts')} | "
                     + " | ".join(_pct(ps.get(s)) for s in skills) + f" | {_pct(r.get('task_success'))} |")
        sim = (r.get("provenance") or {}).get("sim_version")
        cmds.append(f"[{k}] `{_eval_command(r, folder)}` (simulator {sim})")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {c}" for c in cmds)


def _front_matter(cfg: dict, license: str) -> str:
    tags = "\n".join(f"- {t}" for t in TAGS)
    return f"---\nlibrary_name: qdp\nlicense: {license}\npipeline_tag: robotics\ntags:\n{tags}\n---\n"


def model_card(folder: str | Path, results: list[str | Path] = (), name: str | None = None,
               notes: str | None = None, license: str = "mit") -> str:
    """The model card (``README.md``) text of a policy folder; ``results``: ``qdp eval`` results
    files made by exactly these weights (:class:`ModelCardError` otherwise)."""
    folder = Path(folder)
    cfg = folder_config(folder)
    sums = {n: m["sha256"] for n, m in cfg["models"].items()}
    res = [_read_result(Path(p), sums) for p in results]
    name = name or folder.name
    manifest = {}
    if (folder / "manifest.json").is_file():
        try:
            manifest = json.loads((folder / "manifest.json").read_text())
        except json.JSONDecodeError as e:
            raise ModelCardError(f"{folder / 'manifest.json'}: not JSON ({e})") from None
    rel = os.path.relpath(folder) if not folder.is_absolute() else str(folder)
    out = [_front_matter(cfg, license), f"# {name}\n",
           "The low level of the Query-Centric Diffusion Policy (QDP) for robotic furniture assembly, trained and "
           "evaluated with qdp in its MuJoCo re-creation of FurnitureBench's "
           f"{' and '.join(cfg['furniture'])} task: a PointNet query-centric encoder (the queried part's pose and "
           "the contact point from a point cloud and the end-effector state) and one diffusion action decoder "
           "(temporal U-Net with FiLM) per skill, each turning those states into chunks of end-effector actions. "
           "A planner (Set-of-Mark images and a VLM, or qdp's offline planner) chooses the queries.\n",
           "## Files\n", "| model | kind | skill | training step | weights | checksum (sha256 of meta.json + weights) |",
           "|---|---|---|---|---|---|"]
    for n, m in cfg["models"].items():
        out.append(f"| `{n}` | {m['kind']} | {m['skill'] or '–'} | {m['step']} | `{m['weights']}` "
                   f"({m['bytes'] / 1e6:.1f} MB) | `{m['sha256'][:16]}…` |")
    out += ["", f"`{CONFIG}` holds every model's configuration; each `meta.json` its normalisers.\n",
            "## Use\n", "```bash",
            "bash scripts/setup.sh   # in a clone of qdp: installs it and its pinned dependencies",
            f"huggingface-cli download USER/{name} --local-dir checkpoints/{name}   # or git clone the repository",
            f"qdp eval --policy qdp --policy-dir checkpoints/{name} --furniture one_leg --cloud rendered --pose-refine icp-rig",
            f"qdp demo --checkpoints checkpoints/{name}",
            "```\n", "In Python: `qdp.policies.qdp.runtime.load_qdp(furniture, {skill: folder / f'decoder_{skill}'}, "
            "folder / 'encoder')`.\n"]
    out.append("## Training\n")
    if manifest:
        if manifest.get("collect"):
            out.append(f"Demonstrations: `{manifest['collect']}`\n")
        for n, m in (manifest.get("models") or {}).items():
            out.append(f"- `{n}` (step {m.get('step')}, stored as {m.get('dtype', 'float32')}): `{m.get('command')}`")
        out.append("")
    else:
        for n, m in cfg["models"].items():
            t = m["trained_on"]
            out.append(f"- `{n}`: step {m['step']} on `{t['store']}` ({t['episodes']} episodes, {t['cloud']} clouds)"
                       + (f" and {', '.join(f'`{s}`' for s in t['extra_stores'])}" if t["extra_stores"] else ""))
        out.append("")
    out.append("## Results\n")
    if res:
        out += ["Success rate per skill (of the episodes that reached it) and of the whole task, mean ± standard "
                "deviation over repetitions, each from the command under the table:\n", results_table(res, rel), ""]
    else:
        out.append("No evaluation attached (`qdp export hub FOLDER --results R.json`).\n")
    out += ["## Limitations\n",
            "Trained and evaluated in simulation only (qdp's MuJoCo scene, a Franka Panda under operational-space "
            "control); not tried on a real arm. The `synthetic` cloud rows compose the encoder's cloud from the "
            "simulator's true part poses (the paper's simulation protocol); the `rendered` rows see only the "
            "four simulated depth cameras through the rig pipeline.\n"]
    if notes:
        out += [notes.strip(), ""]
    return "\n".join(out).rstrip() + "\n"


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)  # a kill leaves the old file or the new one, never half of one


def export_hub(folder: str | Path, results: list[str | Path] = (), name: str | None = None,
               notes: str | None = None, license: str = "mit") -> dict:
    """Write ``config.json`` and ``README.md`` into ``folder`` (each replaced atomically); the
    weights and ``meta.json`` files are not touched. Returns what was written."""
    folder = Path(folder)
    text = model_card(folder, results, name=name, notes=notes, license=license)  # checks everything first
    cfg = folder_config(folder)
    _write(folder / CONFIG, json.dumps(cfg, indent=1) + "\n")
    _write(folder / CARD, text)
    return {"folder": str(folder), "card": str(folder / CARD), "config": str(folder / CONFIG),
            "models": sorted(cfg["models"]), "results": [str(p) for p in results]}


__all__ = ["CARD", "CONFIG", "ModelCardError", "export_hub", "folder_config", "model_card", "results_table"]
