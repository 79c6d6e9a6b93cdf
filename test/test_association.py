"""Vote tallies, vote-share probabilities, majority, Hungarian assignment and the associations payload."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from byenc_ros.association import AssociationState, ScoreMatrix
from byenc_ros.wire import PayloadError, associations_payload, validate


def test_tally_probabilities_and_majority() -> None:
    state = AssociationState([3, 1, 2, 2])
    state.add_votes(10, [1, 1, 2])
    state.add_votes(10, np.array([1, 3, 3]))
    state.add_votes(20, [2, 3])
    state.add_votes(20, [3, 2])
    assert state.reference_ids == (1, 2, 3)
    assert state.new_ids == (10, 20)
    assert state.tally(10) == {1: 3, 2: 1, 3: 2}
    assert state.observations(10) == 2 and state.observations(99) == 0
    assert state.tally(99) == {}
    new_ids, reference_ids, shares = state.probabilities()
    np.testing.assert_array_equal(new_ids, [10, 20])
    np.testing.assert_array_equal(reference_ids, [1, 2, 3])
    np.testing.assert_allclose(shares, [[3 / 6, 1 / 6, 2 / 6], [0.0, 0.5, 0.5]])
    assert state.majority(10) == 1
    assert state.majority(20) == 2  # 2 and 3 tie: the lower id
    assert state.majority(99) is None


def test_votes_for_unknown_reference_ids_are_rejected() -> None:
    state = AssociationState([1, 2])
    with pytest.raises(ValueError, match=r"unknown reference ids .* new id 5: \[7\]"):
        state.add_votes(5, [1, 7])
    assert state.new_ids == ()
    with pytest.raises(ValueError, match="new id must be >= 1"):
        state.add_votes(0, [1])
    with pytest.raises(ValueError, match="must be 1-D"):
        state.add_votes(5, [[1, 2], [2, 1]])  # two observations need two calls


def brute_force_best_total(scores: np.ndarray) -> float:
    n, m = scores.shape
    if n <= m:
        return max(sum(scores[r, c] for r, c in enumerate(cols)) for cols in itertools.permutations(range(m), n))
    return max(sum(scores[r, c] for c, r in enumerate(rows)) for rows in itertools.permutations(range(n), m))


@pytest.mark.parametrize(("n_new", "n_ref"), [(5, 3), (3, 5), (4, 4), (6, 1)])
def test_hungarian_is_optimal_on_rectangular_matrices(n_new: int, n_ref: int) -> None:
    rng = np.random.default_rng(n_new * 10 + n_ref)
    state = AssociationState(range(1, n_ref + 1))
    for new_id in range(101, 101 + n_new):
        for _ in range(int(rng.integers(1, 4))):
            state.add_votes(new_id, rng.integers(1, n_ref + 1, 10))
    assignment = state.assign()
    assert len(assignment.matches) == min(n_new, n_ref)
    assert len(set(assignment.matches.values())) == len(assignment.matches)
    total = sum(assignment.score_of(i) for i in assignment.matches)
    assert total == pytest.approx(brute_force_best_total(state.probabilities().scores))
    assert set(assignment.unmatched_new_ids) == set(range(101, 101 + n_new)) - set(assignment.matches)
    assert set(assignment.unmatched_reference_ids) == set(range(1, n_ref + 1)) - set(assignment.matches.values())


def test_hungarian_resolves_a_contested_majority() -> None:
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 9 + [2])
    state.add_votes(11, [1] * 6 + [2] * 4)
    assignment = state.assign()
    assert state.majority(10) == state.majority(11) == 1
    assert assignment.matches == {10: 1, 11: 2}
    assert assignment.score_of(11) == pytest.approx(0.4)


def test_more_new_than_reference_objects_leaves_the_weakest_unmatched() -> None:
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 10)
    state.add_votes(11, [2] * 9 + [1])
    state.add_votes(12, [1] * 5 + [2] * 5)
    assignment = state.assign()
    assert assignment.matches == {10: 1, 11: 2}
    assert assignment.unmatched_new_ids == (12,)
    assert assignment.unmatched_reference_ids == ()
    assert assignment.score_of(12) == 0.0


def test_more_reference_than_new_objects_reports_unmatched_references() -> None:
    state = AssociationState([1, 2, 3, 4])
    state.add_votes(10, [3] * 8 + [1] * 2)
    state.add_votes(11, [4] * 7 + [3] * 3)
    assignment = state.assign()
    assert assignment.matches == {10: 3, 11: 4}
    assert assignment.unmatched_reference_ids == (1, 2)


def test_min_score_lets_an_unknown_object_stay_unmatched() -> None:
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1] * 10)
    state.add_votes(11, [2] * 9 + [3])
    state.add_votes(12, [1] * 4 + [2] * 3 + [3] * 3)  # an added object: no clear match, 3 is left
    assert state.assign().matches == {10: 1, 11: 2, 12: 3}
    assignment = state.assign(min_score=0.5)
    assert assignment.matches == {10: 1, 11: 2}
    assert assignment.unmatched_new_ids == (12,)
    assert assignment.unmatched_reference_ids == (3,)
    # A pair exactly at min_score is kept.
    assert state.assign(min_score=0.3).matches == {10: 1, 11: 2, 12: 3}


def test_min_score_is_optimal_not_a_filter_after_matching() -> None:
    # Each match must earn more than min_score: the total of (score - min_score) over matches is maximised.
    state = AssociationState([1, 2])
    other = ScoreMatrix(np.array([10, 11]), np.array([1, 2]), np.array([[0.7, 0.45], [0.6, 0.2]]))
    assert state.assign(other).matches == {10: 2, 11: 1}  # 1.05 beats 0.7 + 0.2
    assert state.assign(other, min_score=0.3).matches == {10: 2, 11: 1}  # gains 0.15 + 0.3
    # Filtering the plain result would keep 11->1 (0.6); the optimum re-pairs to 10->1 (0.7).
    assert state.assign(other, min_score=0.5).matches == {10: 1}
    assert state.assign(other, min_score=0.75).matches == {}


def test_other_scores_break_a_tie_and_are_weighted() -> None:
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 5 + [2] * 5)  # near-duplicates 1 and 2: BYE cannot tell
    appearance = ScoreMatrix(np.array([10]), np.array([1, 2]), np.array([[0.3, 0.7]]))
    combined = state.assign(appearance, weight=0.5)
    assert combined.matches == {10: 2}
    np.testing.assert_allclose(combined.scores, [[0.5 + 0.15, 0.5 + 0.35]])
    assert combined.score_of(10) == pytest.approx(0.85)
    with pytest.raises(ValueError, match="weight"):
        state.assign(appearance, weight=-1.0)


def test_other_alone_gives_its_own_baseline_and_unknown_references_fail() -> None:
    state = AssociationState([1, 2, 3])
    appearance = ScoreMatrix(np.array([20, 10]), np.array([3, 1, 2]), np.array([[0.8, 0.1, 0.1], [0.2, 0.5, 0.3]]))
    assignment = state.assign(appearance)
    assert assignment.new_ids == (10, 20)
    assert assignment.matches == {10: 1, 20: 3}
    foreign = ScoreMatrix(np.array([10]), np.array([9]), np.array([[1.0]]))
    with pytest.raises(ValueError, match=r"unknown to the association: \[9\]"):
        state.assign(foreign)


def test_assignment_and_payload_do_not_depend_on_vote_order() -> None:
    rng = np.random.default_rng(5)
    votes = [(int(rng.integers(10, 16)), rng.integers(1, 6, 10).tolist()) for _ in range(60)]
    first, second = AssociationState(range(1, 6)), AssociationState(range(5, 0, -1))
    for new_id, neighbours in votes:
        first.add_votes(new_id, neighbours)
    for new_id, neighbours in reversed(votes):
        second.add_votes(new_id, neighbours)
    assert (associations_payload(first, 1, 2, final=True, method="bye")
            == associations_payload(second, 1, 2, final=True, method="bye"))


def test_payload_follows_the_schema_and_round_trips_as_json() -> None:
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1] * 7 + [2] * 3)
    state.add_votes(10, [1] * 10)
    state.add_votes(11, [2] * 10)
    state.add_votes(12, [2] * 6 + [1] * 4)
    payload = associations_payload(state, 1_700_000_000, 500, final=False, method="bye")
    validate(payload, "associations")
    assert json.loads(json.dumps(payload)) == payload
    assert payload["schema"] == "byenc_ros/associations/1"
    assert payload["stamp"] == {"sec": 1_700_000_000, "nanosec": 500}
    objects = {o["new_id"]: o for o in payload["objects"]}
    assert objects[10] == {
        "new_id": 10,
        "reference_id": 1,
        "score": pytest.approx(0.85),
        "majority_id": 1,
        "votes": {"1": 17, "2": 3},
        "observations": 2,
        "probabilities": {"1": pytest.approx(0.85), "2": pytest.approx(0.15)},
    }
    assert objects[11]["reference_id"] == 2
    assert objects[12]["reference_id"] == 3 and objects[12]["majority_id"] == 2
    assert payload["unmatched_reference_ids"] == []
    unmatched = associations_payload(state, 3, 0, final=True, method="bye", assignment=state.assign(min_score=0.5))
    validate(unmatched, "associations")
    assert {o["new_id"]: o["reference_id"] for o in unmatched["objects"]} == {10: 1, 11: 2, 12: None}
    assert unmatched["unmatched_reference_ids"] == [3]


def test_payload_of_appearance_only_rows_follows_the_schema() -> None:
    state = AssociationState([1, 2])
    appearance = ScoreMatrix(np.array([7]), np.array([1, 2]), np.array([[0.4, 0.6]]))
    payload = associations_payload(state, 0, 0, final=True, method="appearance", assignment=state.assign(appearance))
    validate(payload, "associations")
    assert payload["objects"] == [
        {
            "new_id": 7,
            "reference_id": 2,
            "score": 0.6,
            "majority_id": None,
            "votes": {},
            "observations": 0,
            "probabilities": {},
        }
    ]
    assert payload["unmatched_reference_ids"] == [1]


@pytest.mark.parametrize(
    "corrupt",
    [
        lambda p: p.pop("final"),
        lambda p: p.update(schema="byenc_ros/associations/2"),
        lambda p: p["stamp"].update(nanosec=1_000_000_000),
        lambda p: p["objects"][0].update(reference_id="1"),
        lambda p: p["objects"][0].update(votes={"one": 3}),
        lambda p: p["objects"][0].pop("majority_id"),
        lambda p: p.update(unmatched_reference_ids=[0]),
    ],
)
def test_invalid_payloads_fail_validation(corrupt) -> None:
    state = AssociationState([1, 2])
    state.add_votes(10, [1, 2, 1])
    payload = associations_payload(state, 5, 6, final=True, method="bye")
    validate(payload, "associations")
    corrupt(payload)
    with pytest.raises(PayloadError, match="invalid associations payload"):
        validate(payload, "associations")


def test_payload_rejects_bad_stamps_and_foreign_assignments() -> None:
    state = AssociationState([1, 2])
    state.add_votes(10, [1])
    with pytest.raises(ValueError, match="invalid stamp"):
        associations_payload(state, 1, 1_000_000_000, final=False, method="bye")
    with pytest.raises(ValueError, match="integers"):
        associations_payload(state, 1.5, 0, final=False, method="bye")
    other = AssociationState([1, 2, 3])
    other.add_votes(10, [3])
    with pytest.raises(ValueError, match="other reference ids"):
        associations_payload(state, 1, 0, final=False, method="bye", assignment=other.assign())


def test_score_matrix_checks_its_shape_and_ids() -> None:
    with pytest.raises(ValueError, match=r"do not match 2 new x 3 reference"):
        ScoreMatrix(np.array([1, 2]), np.array([1, 2, 3]), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="duplicates"):
        ScoreMatrix(np.array([1, 1]), np.array([1]), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="NaN"):
        ScoreMatrix(np.array([1]), np.array([1]), np.array([[np.nan]]))
    empty = ScoreMatrix(np.zeros(0, dtype=np.int64), np.array([4]), [])
    assert empty.scores.shape == (0, 1)
