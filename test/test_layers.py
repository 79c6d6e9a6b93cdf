"""The package's layers: what each entry point imports, and the one method table shared by `evaluate` and the
association node (including the clip methods, whose weights must be on disk)."""

from __future__ import annotations

import json
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import plane_frame
from ros_helpers import REPO, untrained_model_dir

import byenc_ros
from byenc_ros.association import AssociationState
from byenc_ros.bag_io import write_trial
from byenc_ros.cli import evaluate
from byenc_ros.methods import METHODS, method_assignment, method_provider, parse_method, provider_scores
from byenc_ros.scores import AppearanceScores, ScoreProviderError

# (tqdm is not here: torch itself imports it, through torch.hub)
OFFLINE_ONLY = ("byenc_ros.training", "byenc_ros.scene_training", "byenc_ros.evaluation", "byenc_ros.offline",
                "byenc_ros.sim", "byenc_ros.cli", "matplotlib", "pybullet")


def imported_modules(*modules: str) -> set[str]:
    """sys.modules of a fresh interpreter after importing the given modules."""
    code = ("import importlib, json, sys\n"
            f"for name in {list(modules)!r}: importlib.import_module(name)\n"
            "print(json.dumps(sorted(sys.modules)))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                            check=True)
    return set(json.loads(result.stdout.splitlines()[-1]))


@pytest.mark.parametrize("node", ["mapper_node", "encoder_node", "association_node", "pipeline"])
def test_a_live_node_imports_only_what_it_runs(node: str):
    loaded = imported_modules(f"byenc_ros.nodes.{node}")
    assert not {m for m in loaded if m in OFFLINE_ONLY or m.startswith(tuple(f"{o}." for o in OFFLINE_ONLY))}


def test_the_core_never_imports_the_simulator():
    core = [f"byenc_ros.{m.name}" for m in pkgutil.iter_modules(byenc_ros.__path__) if m.name not in ("sim", "cli")]
    assert "byenc_ros.mapping" in core and "byenc_ros.wire" in core
    loaded = imported_modules(*core, "byenc_ros.cli.trainer", "byenc_ros.cli.evaluate", "byenc_ros.cli.play")
    assert not {m for m in loaded if m.startswith(("byenc_ros.sim", "pybullet"))}


def test_every_method_name_parses_and_unknown_ones_are_listed():
    assert [parse_method(name).name for name in METHODS] == list(METHODS)
    assert parse_method("bye+appearance").votes and parse_method("bye+appearance").provider == "appearance"
    assert not parse_method("clip").votes and parse_method("bye").provider is None
    with pytest.raises(ValueError, match=re.escape("unknown method 'bye+nothing'; known: bye, bye-majority")):
        parse_method("bye+nothing")


def test_clip_methods_load_their_weights_from_the_given_file_only(tmp_path: Path):
    missing = tmp_path / "clip.bin"
    for name in ("bye+clip", "clip"):
        with pytest.raises(ScoreProviderError, match=f"CLIP checkpoint {missing} does not exist"):
            method_provider(parse_method(name), missing)
        with pytest.raises(ScoreProviderError, match="needs open_clip weights on disk"):
            method_provider(parse_method(name), None)
    assert isinstance(method_provider(parse_method("bye+appearance")), AppearanceScores)
    assert method_provider(parse_method("bye-majority")) is None


def test_evaluate_with_bye_clip_names_the_missing_weights_file(tmp_path: Path, capsys: pytest.CaptureFixture):
    bag = tmp_path / "trial"
    write_trial(bag, [plane_frame(i) for i in range(3)])
    model = untrained_model_dir(tmp_path / "model", reference_ids=(7, 300))
    status = evaluate.main(["--model", str(model), "--bag", str(bag), "--device", "cpu", "--method", "bye+clip",
                            "--clip-weights", str(tmp_path / "nowhere.bin")])
    assert status == 2
    assert f"CLIP checkpoint {tmp_path / 'nowhere.bin'} does not exist" in capsys.readouterr().err


def test_method_assignments_from_one_state():
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1, 1, 1, 2])
    state.add_votes(11, [1, 1, 3, 3])  # a tie, majority 1 (lowest id): the Hungarian gives it 3
    assert method_assignment(parse_method("bye-majority"), state, None).matches == {10: 1, 11: 1}
    assert method_assignment(parse_method("bye"), state, None).matches == {10: 1, 11: 3}
    rng = np.random.default_rng(0)
    clouds = {i: np.hstack([rng.normal(0, 0.05 * i, (200, 3)), np.full((200, 3), 0.2 * i)]) for i in (1, 2, 3)}
    new_clouds = {10: clouds[2], 11: clouds[1]}  # appearance alone says 10 is 2 and 11 is 1
    other = provider_scores(AppearanceScores(), new_clouds, clouds)
    assert method_assignment(parse_method("appearance"), state, other).matches == {10: 2, 11: 1}
    assert method_assignment(parse_method("bye+appearance"), state, other, weight=10.0).matches == {10: 2, 11: 1}
    assert method_assignment(parse_method("bye+appearance"), state, None).matches == {10: 1, 11: 3}  # not scored yet


def test_rosbags_and_rclpy_builders_give_the_same_contract_messages():
    from rclpy.serialization import deserialize_message

    from byenc_ros.bag_io import CAMERA_FRAME, TYPESTORE, WORLD_FRAME, TrialFormat, frame_messages
    from byenc_ros.ros_messages import frame_messages as ros_frame_messages

    frame, types = plane_frame(1), TrialFormat().types()
    from_bag, from_rclpy = frame_messages(frame), ros_frame_messages(frame, CAMERA_FRAME, WORLD_FRAME)
    assert set(from_bag) == set(from_rclpy) == set(types)
    for key, message in from_bag.items():
        received = deserialize_message(bytes(TYPESTORE.serialize_cdr(message, types[key])), type(from_rclpy[key]))
        assert received == from_rclpy[key], key  # every field (CDR padding bytes may differ)


def test_simulate_without_the_optional_simulator_packages_says_what_to_install(tmp_path: Path):
    code = ("import sys; sys.modules['pybullet'] = None\n"  # as if pybullet were not installed
            "from byenc_ros.cli import simulate\n"
            f"sys.exit(simulate.main(['--out', {str(tmp_path / 'scene')!r}, '--seed', '1']))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "simulate: the simulator needs pybullet" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "scene").exists()
