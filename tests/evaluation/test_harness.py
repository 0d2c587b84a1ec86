"""The evaluation harness: protocol, results schema, resume after an interruption, breakdowns."""

import json

import pytest

from qdp.evaluation.harness import EvalConfig, evaluate, read_episodes


def _cfg(**kw):
    base = dict(policy="expert", policy_dir=None, furniture="one_leg", randomness="low", rollouts=2, repetitions=2,
                envs=2, workers=1, seed=500)
    return EvalConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def expert_eval(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "expert.json"
    return out, evaluate(_cfg(), out, progress=False)


# slow: the module's expert fixture runs four episodes; the fast lane runs evaluate() end to end in the
# order breakdown's one episode and checks the log's resume rules in tests/evaluation/test_episode_log.py
@pytest.mark.slow
def test_expert_rows_have_the_schema_and_chained_rates(expert_eval):
    out, res = expert_eval
    assert json.loads(out.read_text()) == res
    assert res["schema"] == "qdp-eval" and res["schema_version"] == 1
    assert res["skills"] == ["stabilize", "grasp", "insert", "screw"]
    assert len(res["episodes"]) == 4 and {e["repetition"] for e in res["episodes"]} == {0, 1}
    assert [e["seed"] for e in res["episodes"]] == [500, 501, 1500, 1501]
    for s, v in res["per_skill"].items():
        assert len(v["per_repetition"]) == 2 and 0.0 <= v["mean"] <= 1.0
    # the expert solves low randomness; a failure would carry a cause
    assert res["task_success"]["mean"] == 1.0
    for e in res["episodes"]:
        assert [o["skill"] for o in e["outcomes"]] == res["skills"]
        assert all(o["cause"] is None for o in e["outcomes"] if o["success"])
    # provenance: the simulator and the (here: no) models; the log's header says the same
    import qdp

    assert res["provenance"]["sim_version"] == qdp.SIM_VERSION and res["provenance"]["models"] == {}
    head = json.loads((out.with_name("expert.episodes") / "header.json").read_text())
    assert head["kind"] == "qdp-eval" and head["provenance"]["sim_version"] == qdp.SIM_VERSION
    assert res["row"] is None  # the expert is no row of the paper's table


@pytest.mark.slow
def test_interrupted_evaluation_resumes_without_rerunning_recorded_episodes(expert_eval, tmp_path):
    src, full = expert_eval
    out = tmp_path / "expert.json"
    folder = tmp_path / "expert.episodes"
    folder.mkdir()
    (folder / "header.json").write_text((src.with_name("expert.episodes") / "header.json").read_text())
    lines = (src.with_name("expert.episodes") / "part-000.jsonl").read_text().splitlines()
    # killed after three episodes, in the middle of writing the fourth
    (folder / "part-000.jsonl").write_text("\n".join(lines[:3]) + "\n" + lines[3][:40])
    res = evaluate(_cfg(), out, progress=False)
    assert len(read_episodes(folder)) == 4
    assert len((folder / "part-001.jsonl").read_text().splitlines()) == 1  # only the missing episode ran
    assert res["per_skill"] == full["per_skill"] and res["task_success"] == full["task_success"]


@pytest.mark.slow
def test_another_configuration_in_the_same_folder_is_refused(expert_eval):
    out, _ = expert_eval
    with pytest.raises(ValueError, match="another evaluation: configuration randomness = 'low' there, 'med' now"):
        evaluate(_cfg(randomness="med"), out, progress=False)


@pytest.mark.slow
def test_renaming_a_row_resumes_its_episodes(expert_eval, tmp_path):
    import shutil

    src, full = expert_eval
    out = tmp_path / "expert.json"
    shutil.copytree(src.with_name("expert.episodes"), tmp_path / "expert.episodes")
    res = evaluate(_cfg(name="expert-renamed", label="Expert (renamed)"), out, progress=False)
    assert res["label"] == "Expert (renamed)" and res["per_skill"] == full["per_skill"]
    assert len(read_episodes(tmp_path / "expert.episodes")) == len(read_episodes(src.with_name("expert.episodes")))


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError, match="unknown policy"):
        EvalConfig(policy="gpt")
    with pytest.raises(ValueError, match="needs --policy-dir"):
        EvalConfig(policy="qdp", policy_dir=None)
    with pytest.raises(ValueError, match="unknown breakdown"):
        _cfg(breakdown="gravity")


def test_order_breakdown_starts_with_three_legs_in_and_skips_stabilize(tmp_path):
    res = evaluate(_cfg(breakdown="order", rollouts=1, repetitions=1), tmp_path / "o.json", progress=False)
    assert res["skills"] == ["grasp", "insert", "screw"] and res["per_skill"]["stabilize"]["mean"] is None
    ep = res["episodes"][0]
    assert [o["skill"] for o in ep["outcomes"]][0] == "grasp"


# slow: trains the tiny models again; tiny_policy's runtime tests (test_qdp_runtime) are the fast QDP path
@pytest.mark.slow
def test_learned_policies_run_through_the_harness_with_diagnostics(small_store, tmp_path):
    """QDP (estimated states) and QDP-A rows from tiny models: results are JSON, failures carry a cause."""
    from qdp.policies.qdp.config import get_preset
    from qdp.policies.qdp.train import train_decoder, train_encoder

    tiny = get_preset("tiny")
    root = tmp_path / "policy"
    train_encoder(small_store, root / "encoder", tiny.encoder, tiny.encoder_train, progress=False)
    for s in ("stabilize", "grasp", "insert", "screw"):
        train_decoder(small_store, s, root / f"decoder_{s}", tiny.decoder, tiny.decoder_train, progress=False)
    for pol in ("qdp", "qdp-a"):
        res = evaluate(_cfg(policy=pol, policy_dir=str(root), rollouts=1, repetitions=1), tmp_path / f"{pol}.json",
                       progress=False)
        json.loads((tmp_path / f"{pol}.json").read_text())
        outcomes = res["episodes"][0]["outcomes"]
        assert outcomes[0]["skill"] == "stabilize"
        assert not outcomes[-1]["success"] or res["episodes"][0]["success"]  # chained: stops at a failure
        for o in outcomes:
            assert o["cause"] is None if o["success"] else o["cause"] in ("pose_estimation", "manipulation")
            if pol == "qdp":
                assert o["est_error_mm"]["part_pos"] > 0
            else:
                assert o["est_error_mm"] is None


# slow: an expert episode for a diagnostics helper; the runner's step hook is tested fast in test_runner
@pytest.mark.slow
def test_run_rollouts_feeds_every_step_to_the_hook_and_writes_nothing(tmp_path, monkeypatch):
    from qdp.evaluation.harness import run_rollouts

    monkeypatch.chdir(tmp_path)
    seen = []
    eps = run_rollouts(EvalConfig(policy="expert", policy_dir=None, rollouts=1, repetitions=1, envs=1),
                       on_step=lambda slot, env, seed, query, obs, action: seen.append((seed, int(query.skill))))
    assert len(eps) == 1 and eps[0]["seed"] == 20_000
    assert len(seen) == eps[0]["steps"] and {s for _, s in seen} == {0, 1, 2, 3}
    assert [p.name for p in tmp_path.iterdir() if p.name != "MUJOCO_LOG.TXT"] == []  # MuJoCo logs its warnings there


def _shipped_copy(tmp_path):
    """The shipped QDP folder with its model folders linked, but decoder_screw copied (editable)."""
    import shutil
    from pathlib import Path

    src = Path(__file__).resolve().parents[2] / "checkpoints" / "qdp_cpu_square_table"
    dst = tmp_path / "ck"
    dst.mkdir()
    for p in src.iterdir():
        if p.name == "decoder_screw":
            shutil.copytree(p, dst / p.name)
        elif p.is_dir():
            (dst / p.name).symlink_to(p)
    return dst


def test_resuming_with_other_models_or_simulator_is_refused(tmp_path, monkeypatch):
    """The log keeps the models' checksums and the simulator version: a re-run into the same --out
    with retrained weights or a newer simulator is refused before anything runs."""
    from dataclasses import asdict

    import qdp
    from qdp.evaluation.episode_log import EpisodeLog, log_folder
    from qdp.evaluation.harness import LOG_IGNORE
    from qdp.evaluation.policies import model_folders
    from qdp.evaluation.provenance import provenance

    ck = _shipped_copy(tmp_path)
    cfg = EvalConfig(policy="qdp", policy_dir=str(ck), furniture="one_leg", rollouts=1, repetitions=1, envs=1,
                     workers=1)
    out = tmp_path / "qdp.json"
    prov = provenance(model_folders(cfg.policy_choice()))
    assert set(prov["models"]) == {"encoder", "decoder_stabilize", "decoder_grasp", "decoder_insert", "decoder_screw"}
    EpisodeLog.open(log_folder(out), "qdp-eval", asdict(cfg), prov, ignore=LOG_IGNORE)  # as evaluate() starts
    # the same bytes in another folder resume (the checksums decide, not the paths)
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(ck, moved, symlinks=True)
    cfg2 = EvalConfig(**{**asdict(cfg), "policy_dir": str(moved)})
    EpisodeLog.open(log_folder(out), "qdp-eval", asdict(cfg2), provenance(model_folders(cfg2.policy_choice())),
                    ignore=LOG_IGNORE)
    monkeypatch.setattr(qdp, "SIM_VERSION", "qdp-mujoco-999")
    with pytest.raises(ValueError, match="simulator version '.*' there, 'qdp-mujoco-999' now"):
        evaluate(cfg, out, progress=False)
    monkeypatch.undo()
    meta = ck / "decoder_screw" / "meta.json"
    meta.write_text(meta.read_text() + " ")  # "retrained": other bytes at the same path
    with pytest.raises(ValueError, match="model decoder_screw: sha256 .* there, .* now") as e:
        evaluate(cfg, out, progress=False)
    assert "another --out" in str(e.value)
    assert not list(log_folder(out).glob("part-*"))  # nothing ran


def test_results_carry_the_table_row_key():
    assert EvalConfig(policy="qdp", policy_dir="x").row == "qdp"
    assert EvalConfig(policy="qdp", policy_dir="x", breakdown="shape").row == "qdp_v_shape"
    assert EvalConfig(policy="qdp-a", policy_dir="x").row == "qdp_a"
    assert EvalConfig(policy="qdp", policy_dir="x", name="qdp-g8k").row is None  # a row of its own
    assert EvalConfig(policy="qdp", policy_dir="x", name="qdp-quat", row="qdp_wo_rotinv").row == "qdp_wo_rotinv"
    with pytest.raises(ValueError, match="unknown table row"):
        EvalConfig(policy="qdp", policy_dir="x", row="qdp_v_gravity")
