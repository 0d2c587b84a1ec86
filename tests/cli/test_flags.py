"""Every ``qdp`` flag that stands for a configuration field has that field's default, type and
choices, so the command and the library cannot drift apart.

Each row below names a sub-command's flag (its ``dest``), the config field it fills and how the
flag's value maps onto the field. A flag whose default is ``None`` in ``qdp train`` means "the
preset's" and is checked for type and choices only.
"""

from __future__ import annotations

import argparse
import inspect
import math
import typing
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

from qdp.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]


def _sub(parser: argparse.ArgumentParser, *path: str) -> argparse.ArgumentParser:
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


def _action(parser: argparse.ArgumentParser, dest: str) -> argparse.Action:
    found = [a for a in parser._actions if a.dest == dest]
    assert found, f"no flag with dest {dest!r} in {parser.prog}"
    return found[0]


def _default(cls, name: str):
    f = next(f for f in fields(cls) if f.name == name)
    return f.default_factory() if f.default is MISSING else f.default


def _field_type(cls, name: str):
    """The field's value type without ``None`` (``int | None`` -> int)."""
    hints = typing.get_type_hints(cls)
    t = hints[name]
    args = [a for a in typing.get_args(t) if a is not type(None)]
    return args[0] if args else t


def _flag_type(action: argparse.Action):
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse.BooleanOptionalAction)):
        return bool
    return action.type or str


def _identity(v):
    return v


def _none_word(v):
    return None if v == "none" else v


# --------------------------------------------------------------------------- the table
def _collect():
    from qdp.data.collect import CollectConfig

    return CollectConfig


def _eval():
    from qdp.evaluation.harness import EvalConfig

    return EvalConfig


def _hier():
    from qdp.agent.evaluate import HierarchyEvalConfig

    return HierarchyEvalConfig


def _states():
    from qdp.evaluation.onpolicy import StateCollectConfig

    return StateCollectConfig


# (sub-command, flag dest, config, field, flag value -> field value)
ROWS = [
    (("collect",), "furniture", _collect, "furniture", _identity),
    (("collect",), "randomness", _collect, "randomness", _identity),
    (("collect",), "episodes", _collect, "episodes", _identity),
    (("collect",), "seed", _collect, "seed", _identity),
    (("collect",), "workers", _collect, "workers", _identity),
    (("collect",), "keep_failed", _collect, "keep_failed", _identity),
    (("eval",), "policy", _eval, "policy", _identity),
    (("eval",), "policy_dir", _eval, "policy_dir", _identity),
    (("eval",), "encoder_dir", _eval, "encoder_dir", _identity),
    (("eval",), "name", _eval, "name", _identity),
    (("eval",), "label", _eval, "label", _identity),
    (("eval",), "furniture", _eval, "furniture", _identity),
    (("eval",), "randomness", _eval, "randomness", _identity),
    (("eval",), "rollouts", _eval, "rollouts", _identity),
    (("eval",), "repetitions", _eval, "repetitions", _identity),
    (("eval",), "envs", _eval, "envs", _identity),
    (("eval",), "workers", _eval, "workers", _identity),
    (("eval",), "seed", _eval, "seed", _identity),
    (("eval",), "breakdown", _eval, "breakdown", _identity),
    (("eval",), "checkpoint_step", _eval, "checkpoint_step", _identity),
    (("eval",), "encoder_step", _eval, "encoder_step", _identity),
    (("eval",), "action_steps", _eval, "action_steps", _identity),
    (("eval",), "inference_steps", _eval, "inference_steps", _identity),
    (("eval",), "timestep_spacing", _eval, "timestep_spacing", _identity),
    (("eval",), "pose_refine", _eval, "pose_refine", _none_word),
    (("eval",), "jit", _eval, "jit", _identity),
    (("eval",), "cloud", _eval, "cloud", _identity),
    (("eval",), "termination", _eval, "termination", _identity),
    (("eval",), "done_progress", _eval, "done_progress", _identity),
    (("eval",), "hold_until_at_hole", _eval, "hold_until_at_hole", _identity),
    (("eval-hierarchy",), "furniture", _hier, "furniture", _identity),
    (("eval-hierarchy",), "randomness", _hier, "randomness", _identity),
    (("eval-hierarchy",), "low_level", _hier, "low_level", _identity),
    (("eval-hierarchy",), "checkpoints", _hier, "checkpoints", _identity),
    (("eval-hierarchy",), "backend", _hier, "backend", _identity),
    (("eval-hierarchy",), "model", _hier, "model", _identity),
    (("eval-hierarchy",), "base_url", _hier, "base_url", _identity),
    (("eval-hierarchy",), "episodes", _hier, "episodes", _identity),
    (("eval-hierarchy",), "seed", _hier, "seed", _identity),
    (("eval-hierarchy",), "max_queries", _hier, "max_queries", _identity),
    (("eval-hierarchy",), "max_steps", _hier, "max_steps", _identity),
    (("eval-hierarchy",), "max_failures", _hier, "max_failures", _identity),
    (("eval-hierarchy",), "workers", _hier, "workers", _identity),
    (("eval-hierarchy",), "pose_refine", _hier, "pose_refine", _none_word),
    (("eval-hierarchy",), "cloud", _hier, "cloud", _identity),
    (("collect-states",), "encoder_dir", _states, "encoder_dir", _identity),
    (("collect-states",), "furniture", _states, "furniture", _identity),
    (("collect-states",), "randomness", _states, "randomness", _identity),
    (("collect-states",), "episodes", _states, "episodes", _identity),
    (("collect-states",), "seed", _states, "seed", _identity),
    (("collect-states",), "envs", _states, "envs", _identity),
    (("collect-states",), "workers", _states, "workers", _identity),
    (("collect-states",), "chunk", _states, "chunk", _identity),
    (("collect-states",), "cloud", _states, "cloud", _identity),
]


def _row_id(r):
    return f"{' '.join(r[0])}--{r[1].replace('_', '-')}"


@pytest.mark.parametrize("row", ROWS, ids=_row_id)
def test_flag_default_and_type_match_the_config_field(row):
    path, dest, cls_of, name, to_field = row
    cls = cls_of()
    action = _action(_sub(build_parser(), *path), dest)
    want = _default(cls, name)
    got = to_field(action.default)
    assert got == want, f"qdp {' '.join(path)} {action.option_strings[0]} defaults to {action.default!r}; " \
                        f"{cls.__name__}.{name} to {want!r}"
    ftype = _field_type(cls, name)
    if ftype in (int, float, str, bool) and not action.choices:
        assert _flag_type(action) is ftype, f"{action.option_strings[0]} parses {_flag_type(action)}, field is {ftype}"


def test_collect_jitter_flags_match_the_jitter_config():
    from qdp.data.collect import JitterConfig

    c = _sub(build_parser(), "collect")
    j = JitterConfig()
    assert _action(c, "jitter_pos").default == j.pos
    assert math.isclose(math.radians(_action(c, "jitter_yaw_deg").default), j.yaw)
    assert _action(c, "no_jitter").default is (not j.enabled)


@pytest.mark.parametrize("dest", ["out_dir", "tasks", "episodes", "seed", "randomness", "robot", "low_level",
                                  "checkpoints", "pose_refine", "cloud", "camera", "video_every"])
def test_demo_flags_match_run_demo(dest):
    from qdp.agent.demo import run_demo

    flag = {"out_dir": "out"}.get(dest, dest)
    action = _action(_sub(build_parser(), "demo"), flag)
    want = inspect.signature(run_demo).parameters[dest].default
    got = action.default
    if dest == "tasks":
        got = tuple(t for t in got.split(","))
    if dest == "pose_refine":
        got = _none_word(got)
    assert got == want


# ------------------------------------------------------------------------ qdp train
def _train_rows():
    from qdp.policies.qdp.config import FRAMES, POOLS, ROTATIONS, EncoderConfig, DecoderConfig, TrainConfig

    common = [("steps", TrainConfig, "steps", None), ("batch_size", TrainConfig, "batch_size", None),
              ("lr", TrainConfig, "lr", None), ("seed", TrainConfig, "seed", None),
              ("device", TrainConfig, "device", None), ("workers", TrainConfig, "num_workers", None),
              ("threads", TrainConfig, "threads", None)]
    rows = [(m, *r) for m in ("encoder", "decoder", "bc", "dp3") for r in common]
    rows += [("encoder", "rotation", EncoderConfig, "rotation", ROTATIONS), ("encoder", "frame", EncoderConfig, "frame", FRAMES),
             ("encoder", "pool", EncoderConfig, "pool", POOLS), ("encoder", "points", EncoderConfig, "n_points", None),
             ("decoder", "rotation", DecoderConfig, "rotation", ROTATIONS)]
    from qdp.policies.bc.modeling import BcConfig
    from qdp.policies.dp3.modeling import Dp3Config

    rows += [("bc", "points", BcConfig, "n_points", None), ("dp3", "points", Dp3Config, "n_points", None),
             ("encoder", "refine", EncoderConfig, "refine", None), ("encoder", "query", EncoderConfig, "query", None)]
    return rows


@pytest.mark.parametrize("row", _train_rows(), ids=lambda r: f"train {r[0]}--{r[1].replace('_', '-')}")
def test_train_flags_default_to_the_preset_and_parse_the_fields_type_and_choices(row):
    model, dest, cls, name, choices = row
    action = _action(_sub(build_parser(), "train", model), dest)
    assert action.default is None, "qdp train flags default to None: the preset's value"
    ftype = _field_type(cls, name)
    if choices is None:
        assert _flag_type(action) is ftype
    else:
        assert list(action.choices) == list(choices)


def test_train_presets_are_the_configs_presets():
    from qdp.policies.baselines import presets
    from qdp.policies.qdp.config import PRESETS

    for model in ("encoder", "decoder", "bc", "dp3"):
        action = _action(_sub(build_parser(), "train", model), "preset")
        names = PRESETS if model in ("encoder", "decoder") else presets(model)
        assert list(action.choices) == sorted(names) and action.default in names


def test_train_on_off_flags_leave_the_preset_alone_unless_given():
    p = _sub(build_parser(), "train", "encoder")
    base = ["--store", "s.zarr"]
    assert p.parse_args(base).refine is None and p.parse_args(base).query is None
    assert p.parse_args(base + ["--refine"]).refine is True and p.parse_args(base + ["--no-refine"]).refine is False
    assert p.parse_args(base + ["--no-query"]).query is False


def test_a_bad_value_reaches_the_user_as_the_configs_message(tmp_path, capsys):
    from qdp.cli.main import main

    assert main(["train", "decoder", "--store", str(tmp_path / "none.zarr"), "--steps", "0", "--preset", "tiny"]) == 2
    assert "TrainConfig: steps must be an integer >= 1, got 0" in capsys.readouterr().err


# --------------------------------------------------------------------- default paths
@pytest.mark.parametrize("path, dest", [(("eval",), "policy_dir"), (("eval-hierarchy",), "checkpoints"),
                                        (("demo",), "checkpoints")])
def test_default_model_folders_exist_in_a_fresh_clone(path, dest):
    folder = _action(_sub(build_parser(), *path), dest).default
    assert (ROOT / folder).is_dir(), f"qdp {' '.join(path)} defaults to {folder}, which a clone does not hold"


# ------------------------------------------------------------- choices and validation
def test_eval_choices_are_the_configs():
    from qdp.assembly.furniture import FURNITURE
    from qdp.evaluation.harness import BREAKDOWNS, POLICIES
    from qdp.models.diffusion import SPACINGS
    from qdp.sim.randomness import LEVELS

    e = _sub(build_parser(), "eval")
    assert list(_action(e, "policy").choices) == list(POLICIES)
    assert list(_action(e, "breakdown").choices) == [b for b in BREAKDOWNS if b is not None]
    assert list(_action(e, "timestep_spacing").choices) == list(SPACINGS)
    assert set(_action(e, "furniture").choices) == set(FURNITURE)
    assert set(_action(e, "randomness").choices) == set(LEVELS)
    from qdp.policies.chunk_policy import TERMINATIONS

    assert list(_action(e, "termination").choices) == list(TERMINATIONS)


def test_eval_hold_flag_is_on_by_default_and_release_anywhere_turns_it_off():
    e = _sub(build_parser(), "eval")
    assert e.parse_args([]).hold_until_at_hole is True
    assert e.parse_args(["--hold-until-at-hole"]).hold_until_at_hole is True
    assert e.parse_args(["--release-anywhere"]).hold_until_at_hole is False
    with pytest.raises(SystemExit):
        e.parse_args(["--hold-until-at-hole", "--release-anywhere"])


@pytest.mark.parametrize("kw, message", [
    (dict(envs=0), r"envs must be an integer >= 1, got 0"),
    (dict(workers=0), r"workers must be an integer >= 1, got 0"),
    (dict(seed=-1), r"seed must be an integer >= 0, got -1"),
    (dict(action_steps=0), r"action_steps must be an integer >= 1 or None, got 0"),
    (dict(inference_steps=2.5), r"inference_steps must be an integer >= 1 or None"),
    (dict(timestep_spacing="random"), r"timestep_spacing 'random' is not one of \['leading', 'trailing', 'linspace'\]"),
    (dict(randomness="extreme"), r"randomness 'extreme' is not one of \['low', 'med', 'high'\]"),
    (dict(furniture="chair"), r"furniture 'chair' is not one of"),
    (dict(jit=None), r"jit must be True or False, got None"),
    (dict(hold_until_at_hole=None), r"hold_until_at_hole must be True or False, got None"),
])
def test_eval_config_names_the_bad_field(kw, message):
    from qdp.evaluation.harness import EvalConfig

    with pytest.raises(ValueError, match=r"^EvalConfig: .*" + message):
        EvalConfig(**kw)


def test_eval_config_lists_every_bad_field_at_once():
    from qdp.evaluation.harness import EvalConfig

    with pytest.raises(ValueError) as e:
        EvalConfig(envs=0, seed=-3, furniture="chair")
    assert all(f in str(e.value) for f in ("envs", "seed", "furniture"))


@pytest.mark.parametrize("kw, message", [
    (dict(furniture="chair"), r"furniture 'chair' is not one of"),
    (dict(randomness="none"), r"randomness 'none' is not one of"),
    (dict(episodes=0), r"episodes must be an integer >= 1, got 0"),
    (dict(workers=0), r"workers must be an integer >= 1, got 0"),
    (dict(seed=-1), r"seed must be an integer >= 0, got -1"),
])
def test_collect_config_names_the_bad_field(kw, message):
    from qdp.data.collect import CollectConfig

    with pytest.raises(ValueError, match=r"^CollectConfig: " + message):
        CollectConfig(**kw)


def test_collect_jitter_must_not_be_negative():
    from qdp.data.collect import JitterConfig

    with pytest.raises(ValueError, match=r"^JitterConfig: pos must be a number >= 0.0, got -0.001; yaw"):
        JitterConfig(pos=-0.001, yaw=-0.1)
    assert JitterConfig(pos=0.0, yaw=0.0).pos == 0.0  # no jitter is a jitter


def test_collect_states_needs_a_policy_folder():
    from qdp.evaluation.onpolicy import StateCollectConfig

    assert next(f for f in fields(StateCollectConfig) if f.name == "policy_dir").default is MISSING
    assert _action(_sub(build_parser(), "collect-states"), "policy_dir").required
    with pytest.raises(TypeError):
        StateCollectConfig()
    with pytest.raises(ValueError, match=r"^StateCollectConfig: policy_dir must name a folder.*chunk must be"):
        StateCollectConfig(policy_dir="", chunk=0)


def test_an_eval_log_of_the_tri_state_days_resumes_under_what_none_meant(tmp_path):
    """``hold_until_at_hole`` and ``jit`` were None for "the default" (on, off): a log whose header
    says None resumes with those values and only with them."""
    import json

    from qdp.evaluation.episode_log import HEADER
    from qdp.evaluation.harness import EvalConfig, legacy_ignore

    folder = tmp_path / "qdp.episodes"
    folder.mkdir()
    (folder / HEADER).write_text(json.dumps({"config": {"hold_until_at_hole": None, "jit": None}}))
    assert set(legacy_ignore(folder, EvalConfig())) == {"hold_until_at_hole", "jit", "cloud", "robot", "cloud_gripper"}
    assert legacy_ignore(folder, EvalConfig(hold_until_at_hole=False, jit=True)) == ("cloud", "robot", "cloud_gripper")
    (folder / HEADER).write_text(json.dumps({"config": {"hold_until_at_hole": False}}))  # --release-anywhere
    assert legacy_ignore(folder, EvalConfig()) == ("jit", "cloud", "robot", "cloud_gripper")  # compared: False there, True now
    # every log before the robot setting ran the Panda: it resumes on the Panda only
    assert "robot" not in legacy_ignore(folder, EvalConfig(robot="kinova_gen3"))
    # every log before the cloud setting was synthetic: it resumes as synthetic, never as rendered
    assert "cloud" not in legacy_ignore(folder, EvalConfig(cloud="rendered"))
    assert legacy_ignore(tmp_path / "none.episodes", EvalConfig()) == ()


@pytest.mark.slow  # an episode; the rule itself is the fast test above
def test_evaluate_resumes_a_tri_state_log_and_refuses_it_another_value(tmp_path):
    import json

    from qdp.evaluation.episode_log import HEADER, LogMismatch
    from qdp.evaluation.harness import EvalConfig, evaluate

    cfg = dict(policy="expert", furniture="one_leg", randomness="low", rollouts=1, repetitions=1, envs=1, workers=1)
    out = tmp_path / "expert.json"
    evaluate(EvalConfig(**cfg), out, progress=False)
    head = out.with_name("expert.episodes") / HEADER
    h = json.loads(head.read_text())
    h["config"]["hold_until_at_hole"] = None
    del h["config"]["jit"]  # older still: no such field
    head.write_text(json.dumps(h))
    evaluate(EvalConfig(**cfg), out, progress=False)
    assert [p.name for p in head.parent.glob("part-*")] == ["part-000.jsonl"]  # resumed: nothing re-run
    with pytest.raises(LogMismatch, match="hold_until_at_hole = None there, False now"):
        evaluate(EvalConfig(**cfg, hold_until_at_hole=False), out, progress=False)
