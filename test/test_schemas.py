"""Schema lookup (source tree and installed prefix), the votes payload, and malformed votes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from byenc_ros.association import AssociationState
from byenc_ros.bank import MemoryBank
from byenc_ros.wire import PayloadError, load_schema, parse_votes, validate, votes_payload

REPO = Path(__file__).resolve().parents[1]


def test_load_schema_from_the_source_tree() -> None:
    for name in ("associations", "votes", "place_checks"):
        schema = load_schema(name)
        assert schema == json.loads((REPO / "msg_schemas" / f"{name}.schema.json").read_text())
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    with pytest.raises(ValueError, match="unknown schema"):
        load_schema("nonexistent")


def test_load_schema_from_an_installed_prefix(tmp_path: Path) -> None:
    site = tmp_path / "install" / "lib" / "python3.11" / "site-packages"
    shutil.copytree(REPO / "byenc_ros", site / "byenc_ros", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(REPO / "msg_schemas", tmp_path / "install" / "share" / "byenc_ros" / "msg_schemas")
    env = {key: value for key, value in os.environ.items() if key != "AMENT_PREFIX_PATH"}
    env["PYTHONPATH"] = str(site)
    script = (
        "from byenc_ros import wire; "
        "print(wire.schema_path('votes')); print(wire.load_schema('votes')['title'])"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    path, title = result.stdout.splitlines()
    assert path == str(tmp_path / "install" / "share" / "byenc_ros" / "msg_schemas" / "votes.schema.json")
    assert title == "byenc_ros votes"


def test_votes_payload_from_bank_query_parses_and_feeds_the_tally() -> None:
    rng = np.random.default_rng(0)
    bank = MemoryBank(rng.normal(size=(50, 8)).astype(np.float32), rng.integers(1, 4, 50), {})
    ids, distances = bank.query(rng.normal(size=(3, 8)).astype(np.float32), k=5)
    payload = votes_payload(12, 34, 5, [7, 8, 7], ids, distances, [900, 450, 120])
    validate(payload, "votes")
    votes = parse_votes(json.dumps(payload))
    assert (votes.stamp_sec, votes.stamp_nanosec, votes.k) == (12, 34, 5)
    assert [o.new_id for o in votes.observations] == [7, 8, 7]
    assert votes.observations[1].reference_ids == tuple(ids[1].tolist())
    np.testing.assert_allclose(votes.observations[2].distances, distances[2], rtol=1e-6)
    assert votes.observations[0].num_points == 900
    state = AssociationState(bank.reference_ids)
    for observation in votes.observations:
        state.add_votes(observation.new_id, observation.reference_ids)
    assert state.observations(7) == 2 and sum(state.tally(7).values()) == 10


def test_votes_payload_checks_its_arrays() -> None:
    with pytest.raises(ValueError, match="must be equal"):
        votes_payload(0, 0, 2, [1], np.ones((1, 2), dtype=np.int64), np.ones((1, 3)), [10])
    with pytest.raises(ValueError, match="same length"):
        votes_payload(0, 0, 2, [1, 2], np.ones((1, 2), dtype=np.int64), np.ones((1, 2)), [10])
    with pytest.raises(ValueError, match="distances must be finite"):
        votes_payload(0, 0, 2, [1], np.ones((1, 2), dtype=np.int64), -np.ones((1, 2)), [10])
    with pytest.raises(ValueError, match="must be >= 1"):
        votes_payload(0, 0, 2, [0], np.ones((1, 2), dtype=np.int64), np.ones((1, 2)), [10])
    with pytest.raises(ValueError, match="need 1..k=1 neighbours"):
        votes_payload(0, 0, 1, [1], np.ones((1, 2), dtype=np.int64), np.ones((1, 2)), [10])
    empty = votes_payload(3, 4, 10, [], np.zeros((0, 10), dtype=np.int64), np.zeros((0, 10)), [])
    assert parse_votes(json.dumps(empty)).observations == ()


GOOD_VOTES = {
    "schema": "byenc_ros/votes/1",
    "stamp": {"sec": 1, "nanosec": 2},
    "k": 2,
    "observations": [{"new_id": 4, "reference_ids": [1, 2], "distances": [0.1, 0.2], "num_points": 50}],
}


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("{not json", "not valid JSON"),
        (b"\xff\xfe\x00", "not"),
        ("[]", "invalid votes payload at \\(root\\)"),
        (json.dumps({**GOOD_VOTES, "schema": "byenc_ros/votes/0"}), "at schema"),
        (json.dumps({**GOOD_VOTES, "k": 0}), "at k"),
        (json.dumps({key: v for key, v in GOOD_VOTES.items() if key != "stamp"}), "'stamp' is a required"),
        (json.dumps(GOOD_VOTES).replace('"new_id": 4', '"new_id": "4"'), "observations/0/new_id"),
        (json.dumps(GOOD_VOTES).replace("0.2]", "0.2, 0.3]"), "reference_ids and distances differ"),
        (json.dumps(GOOD_VOTES).replace('"k": 2', '"k": 1'), "more than k=1"),
        (json.dumps(GOOD_VOTES).replace("0.1", "NaN"), "NaN is not allowed"),
    ],
)
def test_malformed_votes_raise_value_errors(text: str | bytes, problem: str) -> None:
    assert parse_votes(json.dumps(GOOD_VOTES)).observations[0].reference_ids == (1, 2)
    assert issubclass(PayloadError, ValueError)
    with pytest.raises(PayloadError, match=problem):
        parse_votes(text)
