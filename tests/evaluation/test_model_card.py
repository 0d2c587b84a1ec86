"""``qdp export hub``: a policy folder becomes a Hub model repository (card + config) without its
weights changing, and a card only shows figures made by its own weights."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from qdp.evaluation.model_card import ModelCardError, export_hub
from qdp.evaluation.provenance import model_checksum

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "checkpoints" / "qdp_cpu_square_table"
RESULT = ROOT / "results" / "eval" / "sq5" / "qdp-shipped-icp.json"


@pytest.fixture()
def folder(tmp_path):
    dst = tmp_path / "qdp_cpu_square_table"
    shutil.copytree(SHIPPED, dst, ignore=shutil.ignore_patterns("README.md", "config.json"))
    return dst


def _weights(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
            and p.name in ("meta.json", "model.safetensors")}


def test_the_card_and_config_describe_the_weights_and_leave_them_unchanged(folder):
    huggingface_hub = pytest.importorskip("huggingface_hub")
    before = _weights(folder)
    report = export_hub(folder, [RESULT])
    assert _weights(folder) == before  # nothing the loaders read has changed
    card = huggingface_hub.ModelCard.load(folder / "README.md")  # the Hub's own parser, offline on a path
    assert card.data.library_name == "qdp" and card.data.license == "mit" and "robotics" in card.data.tags
    text = (folder / "README.md").read_text()
    manifest = json.loads((folder / "manifest.json").read_text())
    for m in manifest["models"].values():
        assert m["command"] in text
    res = json.loads(RESULT.read_text())
    assert f"{res['task_success']['mean']:.2f} ± {res['task_success']['std']:.2f}" in text
    assert "--pose-refine icp" in text and "--rollouts 50 --repetitions 5" in text
    cfg = json.loads((folder / "config.json").read_text())
    assert sorted(cfg["models"]) == report["models"] == sorted(manifest["models"])
    for name, m in cfg["models"].items():
        assert m["sha256"] == model_checksum(folder / name)  # the checksum the results' provenance records
        assert (folder / m["weights"]).is_file()
    assert cfg["models"]["decoder_grasp"]["config"]["horizon"] == 16


def test_the_folder_still_loads_as_a_policy_after_the_card(folder):
    from qdp.policies.qdp.runtime import load_qdp

    export_hub(folder, [])
    skills = ("stabilize", "grasp", "insert", "screw")
    policy = load_qdp("one_leg", {s: folder / f"decoder_{s}" for s in skills}, folder / "encoder")
    assert policy is not None
    assert "No evaluation attached" in (folder / "README.md").read_text()


def test_results_of_other_weights_are_refused_and_nothing_is_written(folder, tmp_path):
    res = json.loads(RESULT.read_text())
    res["provenance"]["models"]["decoder_insert"]["sha256"] = "0" * 64
    other = tmp_path / "other.json"
    other.write_text(json.dumps(res))
    with pytest.raises(ModelCardError, match=r"not made by this folder's weights.*decoder_insert"):
        export_hub(folder, [other])
    assert not (folder / "README.md").exists() and not (folder / "config.json").exists()
    # a card already there survives a refused update
    export_hub(folder, [RESULT])
    card = (folder / "README.md").read_text()
    with pytest.raises(ModelCardError):
        export_hub(folder, [other])
    assert (folder / "README.md").read_text() == card


def test_bad_inputs_say_what_is_wrong(folder, tmp_path):
    (tmp_path / "x.json").write_text('{"schema": "qdp-hierarchy"}')
    with pytest.raises(ModelCardError, match="not a qdp eval results file"):
        export_hub(folder, [tmp_path / "x.json"])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ModelCardError, match="not a readable results JSON"):
        export_hub(folder, [tmp_path / "broken.json"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelCardError, match="holds no qdp model"):
        export_hub(tmp_path / "empty")
    with pytest.raises(ModelCardError, match="not a folder"):
        export_hub(tmp_path / "nowhere")


def test_cli_exits_2_with_the_message(folder, tmp_path, capsys):
    from qdp.cli.main import main

    assert main(["export", "hub", str(tmp_path / "nowhere")]) == 2
    assert "not a folder" in capsys.readouterr().err
    notes = tmp_path / "notes.md"
    notes.write_text("Trained on the previous simulator.")
    assert main(["export", "hub", str(folder), "--results", str(RESULT), "--notes", str(notes), "--name", "qdp-cpu"]) == 0
    text = (folder / "README.md").read_text()
    assert text.splitlines()[0] == "---" and "# qdp-cpu" in text and text.rstrip().endswith("previous simulator.")
