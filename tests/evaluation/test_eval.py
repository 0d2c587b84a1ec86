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


@pytest.mark.slow
def test_interrupted_evaluation_resumes_without_rerunning_recorded_episodes(expert_eval, tmp_path):
    src, full = expert_eval
    out = tmp_path / "expert.json"
    folder = tmp_path / "expert.episodes"
    folder.mkdir()
    (folder / "config.json").write_text((src.with_name("expert.episodes") / "config.json").read_text())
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
    with pytest.raises(ValueError, match="another evaluation configuration"):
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


@pytest.mark.slow
def test_order_breakdown_starts_with_three_legs_in_and_skips_stabilize(tmp_path):
    res = evaluate(_cfg(breakdown="order", rollouts=1, repetitions=1), tmp_path / "o.json", progress=False)
    assert res["skills"] == ["grasp", "insert", "screw"] and res["per_skill"]["stabilize"]["mean"] is None
    ep = res["episodes"][0]
    assert [o["skill"] for o in ep["outcomes"]][0] == "grasp"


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
        # chained: the skills run in order and every one but the last succeeded (a failure ends the
        # episode); a successful episode ran them all
        assert [o["skill"] for o in outcomes] == res["skills"][:len(outcomes)]
        assert all(o["success"] for o in outcomes[:-1])
        if res["episodes"][0]["success"]:
            assert len(outcomes) == len(res["skills"]) and outcomes[-1]["success"]
        for o in outcomes:
            assert o["cause"] is None if o["success"] else o["cause"] in ("pose_estimation", "manipulation")
            if pol == "qdp":
                assert o["est_error_mm"]["part_pos"] > 0
            else:
                assert o["est_error_mm"] is None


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
