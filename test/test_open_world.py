"""Open world, one decision at a time: registration of a known rigid motion (also of a symmetric object),
removed vs unseen from a synthetic frustum, novelty calibrated on a bank, the "new object" option of the
Hungarian, and the report and payload that combine them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from byenc_ros import open_world, registration
from byenc_ros.association import AssociationState, ScoreMatrix
from byenc_ros.bank import MemoryBank
from byenc_ros.evaluation import open_world_scores
from byenc_ros.frames import Frame
from byenc_ros.methods import method_assignment, parse_method
from byenc_ros.novelty import calibrate_novelty, novelty_score
from byenc_ros.open_world import (
    ALIKE_MAX_HEIGHT_CHANGE,
    ALIKE_MIN_COLOUR,
    ALIKE_MIN_OVERLAP,
    DEFAULT_MIN_COLOUR,
    DEFAULT_MIN_OVERLAP,
    FIT_MIN_HEIGHT_M,
    FIT_WEIGHT_EXPONENT,
    GLIMPSE_MAX_FRAMES,
    GLIMPSE_MIN_COVERAGE,
    IN_PLACE_MIN_COLOUR,
    IN_PLACE_MIN_OVERLAP,
    MIN_GREY_WORLD_CLOUDS,
    MIN_PARTIAL_COVERAGE,
    PROVIDER_MIN_OVERLAP,
    SEEN_MORE_COVERAGE,
    SEEN_MORE_FITNESS,
    VOTED_VIEW_MAX_HEIGHT_CHANGE,
    VOTED_VIEW_MIN_SHARE,
    ChangeReport,
    ObjectChange,
    PairRegistrations,
    describe_changes,
    fit_quality,
    fit_weighted_shares,
    fits_majority,
    height_fit,
    in_place_matches,
    is_partial_view,
    novel_ids,
    size_fit,
    verified_assignment,
)
from byenc_ros.registration import register, size_gain
from byenc_ros.visibility import (
    PlaceCheckConfig,
    PlaceChecker,
    PlaceEvidence,
    ReferenceViewRecorder,
    ReferenceViews,
    coarse_view,
    hidden_in_reference,
)
from byenc_ros.wire import PayloadError, associations_payload, parse_place_checks, place_checks_payload, validate

RNG = np.random.default_rng(4)


def box_surface(centre: np.ndarray, half: np.ndarray, count: int, colour: tuple[float, float, float]) -> np.ndarray:
    """(count, 6) points on the faces of an axis-aligned box, one colour."""
    points = RNG.uniform(-1.0, 1.0, (count, 3)) * half
    face = RNG.integers(0, 3, count)
    points[np.arange(count), face] = np.sign(points[np.arange(count), face]) * half[face]
    return np.hstack([points + centre, np.tile(colour, (count, 1))])


def yaw_motion(yaw_deg: float, translation: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = translation
    return T


def moved(cloud: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.hstack([cloud[:, :3] @ T[:3, :3].T + T[:3, 3], cloud[:, 3:]])


# an L-shaped object (no symmetry about z) standing at (1, 2, 0.05)
L_SHAPE = np.vstack([box_surface(np.array([1.0, 2.0, 0.05]), np.array([0.10, 0.03, 0.05]), 3000, (0.8, 0.2, 0.2)),
                     box_surface(np.array([1.08, 2.06, 0.05]), np.array([0.02, 0.05, 0.05]), 1500, (0.8, 0.2, 0.2))])


def four_boxes() -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Boxes of four colours in both trials, so that each trial has enough clouds for the colour check: the
    reference clouds (ids 2-5) and the same clouds as new instances (ids 12-15)."""
    boxes = {r: box_surface(np.array([3.0 + r, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 2000, (0.1 * r, 0.5, 0.4))
             for r in (2, 3, 4, 5)}
    return boxes, {10 + r: box for r, box in boxes.items()}


def with_box_votes(state: AssociationState) -> AssociationState:
    """The state with every vote of the four boxes' new instances (12-15) for their own reference objects."""
    for r in (2, 3, 4, 5):
        state.add_votes(10 + r, [r] * 10)
    return state


@pytest.mark.parametrize("yaw_deg, translation", [(70.0, (0.6, -0.4, 0.0)), (-150.0, (-1.2, 0.3, 0.2)),
                                                  (0.0, (0.0, 0.0, 0.0))])
def test_registration_recovers_a_known_rigid_motion_from_a_partial_view(yaw_deg: float, translation: tuple):
    truth = yaw_motion(yaw_deg, translation)
    new = moved(L_SHAPE, truth)
    partial = new[new[:, 0] - new[:, 0].mean() > -0.03]  # roughly the half that one viewpoint sees
    motion = register(L_SHAPE, partial)
    centre = L_SHAPE[:, :3].mean(axis=0)
    assert motion.fitness > 0.95 and motion.rmse < 0.01
    np.testing.assert_allclose(motion.transform[:3, :3] @ centre + motion.translation,
                               truth[:3, :3] @ centre + truth[:3, 3], atol=0.01)
    error = math.degrees(math.acos(np.clip((np.trace(motion.transform[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
    assert error < 3.0


def test_an_icp_that_runs_off_keeps_its_coarse_start(monkeypatch: pytest.MonkeyPatch):
    # an ICP that slides every fit 13 cm down (a sparse reference cloud with poor normals did so in scene 8301)
    def sliding_icp(source, target, start, *args):
        slide = np.eye(4)
        slide[2, 3] = -0.13
        return slide @ start

    monkeypatch.setattr(registration, "_icp", sliding_icp)
    truth = yaw_motion(0.0, (0.0, 0.0, 0.0))
    motion = register(L_SHAPE, moved(L_SHAPE, truth)[::2])
    assert motion.fitness > 0.95 and np.linalg.norm(motion.translation) < 0.01


def test_an_upright_fit_turns_only_about_z_and_the_free_fit_recovers_a_tilt():
    tilt = np.eye(4)
    c, s = math.cos(math.radians(12.0)), math.sin(math.radians(12.0))
    tilt[:3, :3] = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]  # 12 degrees about world x
    centre = L_SHAPE[:, :3].mean(axis=0)
    about_centre = np.eye(4)
    about_centre[:3, 3] = centre
    truth = yaw_motion(40.0, (0.3, 0.2, 0.0)) @ about_centre @ tilt @ np.linalg.inv(about_centre)
    toppled = moved(L_SHAPE, truth)

    def error_deg(motion) -> float:
        cosine = (np.trace(motion.transform[:3, :3].T @ truth[:3, :3]) - 1) / 2
        return math.degrees(math.acos(np.clip(cosine, -1, 1)))

    upright = register(L_SHAPE, toppled)
    assert abs(upright.transform[2, 2] - 1.0) < 1e-9  # no tilt: a yaw and a shift only
    assert error_deg(register(L_SHAPE, toppled, upright=False)) < 3.0 < error_deg(upright)


def test_a_symmetric_object_that_only_moved_reports_no_rotation_and_colour_breaks_the_symmetry():
    cube = box_surface(np.array([0.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 4000, (0.5, 0.5, 0.5))
    resampled = box_surface(np.array([0.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 4000, (0.5, 0.5, 0.5))
    shifted = moved(resampled, yaw_motion(90.0, (0.5, 0.0, 0.0)))  # a 90 degree turn of a cube looks like none
    motion = register(cube, shifted[:, :3])
    assert motion.rotation_deg < 3.0 and motion.moved_distance(cube[:, :3].mean(axis=0)) == pytest.approx(0.5, abs=0.01)
    painted = cube.copy()
    painted[painted[:, 0] > 0.049, 3:] = (0.9, 0.1, 0.1)  # one red face: now the turn is visible
    repainted = resampled.copy()
    repainted[repainted[:, 0] > 0.049, 3:] = (0.9, 0.1, 0.1)
    turned = moved(repainted, yaw_motion(90.0, (0.5, 0.0, 0.0)))
    assert abs(register(painted, turned).rotation_deg - 90.0) < 3.0


def wall_frame(depth_m: float, stamp_ns: int = 0, instance_id: int = 0) -> Frame:
    """A camera at the origin looking along +x (world), seeing a flat wall at depth_m (masked as instance_id)."""
    height, width = 48, 64
    K = np.array([[50.0, 0.0, width / 2], [0.0, 50.0, height / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # optical z = world x, y down
    return Frame(stamp_ns, np.zeros((height, width, 3), np.uint8), np.full((height, width), depth_m, np.float32),
                 np.full((height, width), instance_id, np.int32), K, T)


def test_an_old_place_seen_through_is_free_a_surface_there_occupied_and_out_of_view_nothing():
    at_2m = box_surface(np.array([2.0, 0.0, 0.0]), np.array([0.05, 0.1, 0.1]), 500, (0.5, 0.5, 0.5))
    behind = box_surface(np.array([-2.0, 0.0, 0.0]), np.array([0.05, 0.1, 0.1]), 500, (0.5, 0.5, 0.5))
    checker = PlaceChecker({1: at_2m, 2: behind})
    assert checker.frame_verdicts(wall_frame(4.0)) == {1: ("free", 0)}  # the wall behind the old place: seen through
    assert checker.frame_verdicts(wall_frame(1.95, instance_id=7)) == {1: ("occupied", 7)}  # new instance 7 there
    # an unmasked surface where the object stood 20 cm tall: not the support, something unsegmented is there
    assert checker.frame_verdicts(wall_frame(1.95)) == {1: ("occupied", None)}
    assert checker.frame_verdicts(wall_frame(1.0)) == {}  # something in front: occluded, no evidence
    for _ in range(3):
        checker.update(wall_frame(4.0))
    config = PlaceCheckConfig()
    assert checker.evidence.removed(1, config) and not checker.evidence.removed(2, config)
    assert PlaceEvidence.from_payload(checker.evidence.to_payload()) == checker.evidence
    # another object now stands where object 1 stood: removed once that object is matched elsewhere
    filled = PlaceChecker({1: at_2m})
    for _ in range(4):
        filled.update(wall_frame(1.95, instance_id=7))
    assert not filled.evidence.removed(1, config) and not filled.evidence.removed(1, config, others={8})
    assert filled.evidence.removed(1, config, others={7})
    assert PlaceEvidence.from_payload(filled.evidence.to_payload()) == filled.evidence
    # an unmasked surface at the old depth: free for a flat object (it may be the support it lay on), not for a tall one
    flat = box_surface(np.array([2.0, 0.0, 0.0]), np.array([0.05, 0.1, 0.01]), 500, (0.5, 0.5, 0.5))
    unmasked = PlaceChecker({1: at_2m, 3: flat})
    assert unmasked.frame_verdicts(wall_frame(1.95)) == {1: ("occupied", None), 3: ("occupied", 0)}
    for _ in range(4):
        unmasked.update(wall_frame(1.95))
    assert unmasked.evidence.removed(3, config) and not unmasked.evidence.removed(1, config)
    assert unmasked.evidence.occupied[1] == 4 and 1 not in unmasked.evidence.occupied_by
    assert PlaceEvidence.from_payload(unmasked.evidence.to_payload()) == unmasked.evidence


def floor_frame(boxes: list[tuple[np.ndarray, np.ndarray]]) -> Frame:
    """A camera 1 m above the floor (z = 0) looking down at 45 degrees at (1, 0, 0); depth ray-cast per pixel onto
    the floor and onto unmasked axis-aligned boxes (centre, half extents)."""
    height, width = 120, 160
    K = np.array([[150.0, 0.0, width / 2], [0.0, 150.0, height / 2], [0.0, 0.0, 1.0]])
    eye, forward = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, -1.0]) / math.sqrt(2)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([right, -np.cross(right, forward), forward], axis=1), eye
    v, u = np.mgrid[0:height, 0:width] + 0.5
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(rays[..., 2] < 0, -eye[2] / rays[..., 2], np.inf)  # optical z = 1 per unit of ray
        for centre, half in boxes:
            first, second = (centre - half - eye) / rays, (centre + half - eye) / rays
            near, far = np.minimum(first, second).max(axis=-1), np.maximum(first, second).min(axis=-1)
            depth = np.where((near <= far) & (near > 0) & (near < depth), near, depth)
    return Frame(0, np.zeros((height, width, 3), np.uint8), depth.astype(np.float32),
                 np.zeros((height, width), np.int32), K, T)


def test_an_unmasked_cover_over_a_tall_thin_object_is_not_taken_for_the_floor_it_stood_on():
    """A domino 5.2 cm tall, its old cloud the face the camera saw: fewer than half of its points stand higher over
    its bottom than the depth margin, but most of the measured surface of a cover over it does: occupied by
    something unsegmented. With the cover gone, the floor shows through: removed."""
    centre, half = np.array([1.0, 0.0, 0.026]), np.array([0.013, 0.013, 0.026])
    domino = box_surface(centre, half, 2400, (0.9, 0.9, 0.9))
    domino = domino[np.isclose(domino[:, 0], centre[0] - half[0])]  # the face towards the camera
    config = PlaceCheckConfig()
    assert np.mean(domino[:, 2] > config.margin_m) < config.raised_fraction
    covered, taken = PlaceChecker({1: domino}), PlaceChecker({1: domino})
    cover = floor_frame([(centre + [0.0, 0.0, 0.0025], half + 0.005)])
    assert covered.frame_verdicts(cover) == {1: ("occupied", None)}
    for _ in range(config.min_free_frames):
        covered.update(cover)
        taken.update(floor_frame([]))
    assert not covered.evidence.removed(1, config) and taken.evidence.removed(1, config)


def clustered_bank(seed: int = 0) -> tuple[MemoryBank, np.ndarray]:
    """Six objects, 60 observations each: unit embeddings around one centre per object; one more centre."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(7, 32))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    ids = np.repeat(np.arange(1, 7), 60)
    embeddings = centres[ids - 1] + rng.normal(0, 0.04, (len(ids), 32))
    bank = MemoryBank(embeddings / np.linalg.norm(embeddings, axis=1, keepdims=True), ids,
                      {i: np.zeros(3) for i in range(1, 7)})
    return bank, centres[6]


def test_novelty_calibrated_on_the_bank_rejects_an_unseen_object_and_keeps_known_ones():
    bank, stranger = clustered_bank()
    novelty = calibrate_novelty(bank, k=10)
    assert len(novelty.known) == 6 and max(novelty.known) < novelty.threshold
    rng = np.random.default_rng(1)

    def score(centre: np.ndarray) -> float:
        queries = centre + rng.normal(0, 0.08, (20, 32))
        queries /= np.linalg.norm(queries, axis=1, keepdims=True)
        _, distances = bank.query(queries.astype(np.float32), 10)
        return novelty_score(distances.mean(axis=1).tolist())

    known_centre = np.asarray(bank.embeddings)[bank.instance_ids == 3].mean(axis=0)
    assert not novelty.is_new(score(known_centre / np.linalg.norm(known_centre)))
    assert novelty.is_new(score(stranger))
    assert not novelty.is_new(None)
    few = MemoryBank(np.asarray(bank.embeddings)[::10], bank.instance_ids[::10], bank.centroids)  # 6 per object
    assert calibrate_novelty(few, k=10) is None  # too few observations to leave nearby ones out


def test_a_novel_instance_takes_the_new_object_option_in_every_vote_method():
    state = AssociationState([1, 2])
    state.add_votes(10, [1, 1, 1], [0.05, 0.05, 0.05])
    state.add_votes(11, [1, 1, 2], [0.9, 0.9, 0.9])  # votes for 1, but far from every bank entry
    novelty = calibrate_novelty(clustered_bank()[0], k=3)
    novel = novel_ids(state, novelty)
    assert novel == {11}
    for method in ("bye", "bye-majority", "bye+appearance"):
        assignment = method_assignment(parse_method(method), state, None, novel=novel)
        assert assignment.matches == {10: 1} and 11 in assignment.unmatched_new_ids, method
    assert method_assignment(parse_method("bye"), state, None).matches == {10: 1, 11: 2}  # closed world


def test_change_report_and_payload_say_moved_unchanged_added_removed_and_unseen():
    state = AssociationState([1, 2, 3, 4])
    for new_id, reference_id in ((10, 1), (11, 2), (12, 3)):
        state.add_votes(new_id, [reference_id] * 4, [0.1] * 4)
    state.add_votes(13, [4, 4], [0.9, 0.9])
    assignment = state.assign(min_score={13: float("inf")})  # 13 is new: 4 stays unmatched
    assert assignment.unmatched_reference_ids == (4,)
    shape = L_SHAPE
    reference = {1: shape, 2: moved(shape, yaw_motion(0.0, (3.0, 0.0, 0.0))), 3: moved(shape, yaw_motion(0, (0, 3, 0))),
                 4: moved(shape, yaw_motion(0.0, (-3.0, 0.0, 0.0)))}
    truth = yaw_motion(60.0, (0.5, 0.2, 0.0))
    new = {10: moved(reference[1], truth), 11: reference[2], 12: reference[3][::2], 13: shape + [0, 0, 1, 0, 0, 0]}
    evidence = PlaceEvidence()
    evidence.free[4] = 5
    registrations = PairRegistrations(new, reference)
    report = describe_changes(state, assignment, registrations, evidence)
    assert [report.objects[i].status for i in (10, 11, 12, 13)] == ["moved", "unchanged", "unchanged", "added"]
    assert report.removed_reference_ids == (4,) and report.unseen_reference_ids == ()
    assert describe_changes(state, assignment, registrations, PlaceEvidence()).unseen_reference_ids == (4,)
    payload = associations_payload(state, 5, 0, final=True, method="bye", assignment=assignment, changes=report)
    validate(payload, "associations")
    by_id = {o["new_id"]: o for o in payload["objects"]}
    assert by_id[10]["moved"] and not by_id[11]["moved"] and by_id[13]["reference_id"] is None
    np.testing.assert_allclose(by_id[10]["transform"]["translation"], truth[:3, 3], atol=0.02)
    assert by_id[10]["displacement_m"] == pytest.approx(np.linalg.norm(new[10][:, :3].mean(0) - shape[:, :3].mean(0)))
    assert payload["removed_reference_ids"] == [4] and payload["unseen_reference_ids"] == []
    unmatched = {*payload["removed_reference_ids"], *payload["unseen_reference_ids"]}
    assert set(payload["unmatched_reference_ids"]) == unmatched


def test_open_world_scores_count_added_removed_and_unseen_against_gt():
    """gt: 10 is reference 1, 13 added, 14 hidden from the reference trajectory; 4 removed, 5 still there but
    unseen. Calling 5 removed is a false "removed" and a missed "unseen"."""
    state = AssociationState([1, 4, 5])
    state.add_votes(10, [1] * 4, [0.1] * 4)
    assignment = state.assign()
    gt = {"objects": [{"new_id": 10, "reference_id": 1, "moved": False, "reference_position": [0.0, 0.0, 0.0],
                       "new_position": [0.0, 0.0, 0.0], "motion": {"translation": [0.0, 0.0, 0.0], "yaw_deg": 0.0},
                       "symmetry_yaws_deg": [0.0]}],
          "added": [13], "hidden_in_reference": [14], "removed": [4], "hidden_in_new": [5]}
    centre = np.zeros(3)
    objects = {10: ObjectChange(10, 1, "unchanged", centre, centre, None, None),
               **{n: ObjectChange(n, None, "added", centre, None, None, 2.0) for n in (13, 14)}}
    wrong = open_world_scores(gt, assignment, ChangeReport(objects, (4, 5), ()), "bye")
    assert (wrong.added.tp, wrong.added.fp, wrong.added.fn) == (2, 0, 0)
    assert (wrong.removed.tp, wrong.removed.fp, wrong.removed.fn) == (1, 1, 0)
    assert (wrong.unseen.tp, wrong.unseen.fp, wrong.unseen.fn) == (0, 0, 1)
    right = open_world_scores(gt, assignment, ChangeReport(objects, (4,), (5,)), "bye")
    assert right.removed.f1 == right.unseen.f1 == right.added.f1 == 1.0
    assert (right.moved_correct, right.moved_total) == (1, 1)


def test_place_checks_payload_round_trips_and_bad_ones_are_rejected():
    evidence = PlaceEvidence()
    evidence.free.update({3: 4, 9: 1})
    evidence.occupied[9] = 2
    payload = place_checks_payload(evidence, frames=12, stamp_ns=5_000_000_007)
    validate(payload, "place_checks")
    assert payload["stamp"] == {"sec": 5, "nanosec": 7} and payload["frames"] == 12
    assert parse_place_checks(json.dumps(payload)) == evidence
    with pytest.raises(PayloadError, match="place_checks"):
        parse_place_checks(json.dumps({**payload, "free": {"0": 1}}))


def test_per_row_new_object_options_are_chosen_optimally():
    state = AssociationState([1, 2])
    state.add_votes(10, [1, 1, 2, 2, 2])  # 0.4 / 0.6
    state.add_votes(11, [2, 2, 2, 2, 2])  # 0 / 1
    assert state.assign().matches == {10: 1, 11: 2}
    assert state.assign(min_score={10: 0.5}).matches == {11: 2}  # 10's best free pair (0.4) is below its option
    assert state.assign(min_score={10: 0.3}).matches == {10: 1, 11: 2}
    assert state.assign(min_score={11: float("inf")}).matches == {10: 2}  # 11 never matches: 10 takes 2


def test_a_match_whose_clouds_do_not_fit_takes_another_object_or_the_new_object_option():
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1, 1, 1, 2])  # the votes say 10 is the cube 1, but 10 is a large plate: nothing fits
    state.add_votes(11, [2, 2, 2, 1])
    state.add_votes(12, [1, 1, 1, 3])  # the votes say 12 is the cube 1 too, but it is the box 3
    cube = box_surface(np.zeros(3), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    plate = box_surface(np.zeros(3), np.array([0.3, 0.2, 0.01]), 3000, (0.5, 0.5, 0.5))
    box = box_surface(np.zeros(3), np.array([0.12, 0.04, 0.03]), 3000, (0.5, 0.5, 0.5))
    new = {10: moved(plate, yaw_motion(0.0, (1.0, 0.0, 0.0))), 11: moved(L_SHAPE, yaw_motion(30.0, (0.5, 0.0, 0.0))),
           12: moved(box, yaw_motion(0.0, (-1.0, 0.0, 0.0)))}
    registrations = PairRegistrations(new, {1: cube, 2: L_SHAPE, 3: box})
    bye = parse_method("bye")
    assert method_assignment(bye, state, None).matches == {10: 1, 11: 2, 12: 3}  # the votes alone
    verified = verified_assignment(bye, state, None, 1.0, frozenset(), registrations)
    assert registrations.motion(10, 1).overlap < DEFAULT_MIN_OVERLAP <= registrations.motion(11, 2).overlap
    assert verified.matches == {11: 2, 12: 3} and verified.unmatched_new_ids == (10,)
    assert verified.unmatched_reference_ids == (1,)
    majority = verified_assignment(parse_method("bye-majority"), state, None, 1.0, frozenset(), registrations)
    assert majority.matches == {11: 2}  # 10 and 12: their majority pair does not fit


COLOURS = ((0.8, 0.15, 0.15), (0.15, 0.7, 0.2), (0.2, 0.3, 0.8), (0.85, 0.8, 0.2), (0.6, 0.6, 0.6), (0.7, 0.3, 0.7))


def test_a_match_of_the_right_shape_but_another_colour_takes_the_new_object_option():
    # six boxes of one shape, one colour each; in the new trial (30 % darker light) the red box 1 is gone and a
    # blue box of its shape was added (new id 31): its votes say 1, its cloud fits 1's, its colour does not
    half = np.array([0.05, 0.04, 0.06])
    reference = {i + 1: box_surface(np.array([float(i), 0.0, 0.06]), half, 2000, colour)
                 for i, colour in enumerate(COLOURS)}
    dim = np.array([1.0, 1.0, 1.0, 0.7, 0.7, 0.7])
    new = {20 + r: moved(reference[r], yaw_motion(40.0, (0.0, 1.0, 0.0))) * dim for r in range(2, 7)}
    new[31] = moved(box_surface(np.zeros(3), half, 2000, COLOURS[2]), yaw_motion(0.0, (0.0, -1.0, 0.06))) * dim
    state = AssociationState(list(reference))
    for new_id, reference_id in ((*((20 + r, r) for r in range(2, 7)), (31, 1))):
        state.add_votes(new_id, [reference_id] * 8 + [5] * 2, [0.1] * 10)
    registrations = PairRegistrations(new, reference)
    assert registrations.motion(31, 1).overlap >= DEFAULT_MIN_OVERLAP  # the shape fits
    assert registrations.colour_agreement(31, 1) < DEFAULT_MIN_COLOUR
    assert min(registrations.colour_agreement(20 + r, r) for r in range(2, 7)) >= DEFAULT_MIN_COLOUR  # light: no
    bye = parse_method("bye")
    assert method_assignment(bye, state, None).matches[31] == 1  # the votes alone
    verified = verified_assignment(bye, state, None, 1.0, frozenset(), registrations)
    assert verified.matches == {20 + r: r for r in range(2, 7)} and verified.unmatched_reference_ids == (1,)
    few = PairRegistrations({n: new[n] for n in list(new)[:MIN_GREY_WORLD_CLOUDS - 1]}, reference)
    assert few.colour_agreement(22, 2) is None  # too few clouds to white-balance the trial: no colour check


def test_a_partial_view_below_the_overlap_bar_keeps_its_id_when_most_of_its_votes_say_so():
    # the new trial saw the moved L shape from one side only: its cloud lies on the reference cloud, covering 0.82
    seen = moved(L_SHAPE[L_SHAPE[:, 1] < 2.04], yaw_motion(50.0, (0.5, -1.0, 0.0)))
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    registrations = PairRegistrations({10: seen}, {1: L_SHAPE, 2: cube})
    motion = registrations.motion(10, 1)
    assert motion.overlap < DEFAULT_MIN_OVERLAP and is_partial_view(motion)
    bye = parse_method("bye")
    backed = AssociationState([1, 2])
    backed.add_votes(10, [1] * 7 + [2] * 3)
    assert verified_assignment(bye, backed, None, 1.0, frozenset(), registrations).matches == {10: 1}
    weak = AssociationState([1, 2])
    weak.add_votes(10, [1] * 4 + [2] * 6)  # 2 (a cube) does not fit, and 0.4 of the votes do not back the view
    assert verified_assignment(bye, weak, None, 1.0, frozenset(), registrations).unmatched_new_ids == (10,)
    # neither is a piece of it (a small object on part of a larger one) nor a 25 % larger look-alike
    centre = L_SHAPE[:, :3].mean(axis=0)
    piece = L_SHAPE[L_SHAPE[:, 0] < 0.97]
    larger = np.hstack([(L_SHAPE[:, :3] - centre) * 1.25 + centre, L_SHAPE[:, 3:]])
    for other in (piece, larger):
        motion = PairRegistrations({10: moved(other, yaw_motion(50.0, (0.5, -1.0, 0.0)))}, {1: L_SHAPE}).motion(10, 1)
        assert motion.overlap < DEFAULT_MIN_OVERLAP and not is_partial_view(motion)


def test_a_view_of_one_side_keeps_its_id_when_nearly_all_its_votes_colours_and_height_say_so():
    # the moved L shape, half hidden: the new trial saw its front face only (39 % of the reference cloud), no
    # partial view for the coverage bar; four boxes in both trials, for the colour check
    boxes, new_boxes = four_boxes()
    front = moved(L_SHAPE[L_SHAPE[:, 1] < 1.98], yaw_motion(50.0, (0.5, -1.0, 0.0)))
    registrations = PairRegistrations({10: front, **new_boxes}, {1: L_SHAPE, **boxes})
    motion = registrations.motion(10, 1)
    assert motion.reverse_fitness < MIN_PARTIAL_COVERAGE and not is_partial_view(motion)
    assert registrations.height_change(10, 1) <= VOTED_VIEW_MAX_HEIGHT_CHANGE

    def votes(for_the_l: int) -> AssociationState:
        state = AssociationState([1, 2, 3, 4, 5])
        for _ in range(GLIMPSE_MAX_FRAMES + 1):  # not a glimpse
            state.add_votes(10, [1] * for_the_l + [2] * (10 - for_the_l))
        return with_box_votes(state)

    bye = parse_method("bye")
    backed, weak = votes(10), votes(8)
    assert not registrations.misfit(10, 1, backed) and registrations.misfit(10, 1, weak)
    assert VOTED_VIEW_MIN_SHARE > weak.vote_share(10, 1)
    # its share is weighted by how much of the view lies on the reference cloud, not by how much of it it covers
    assert fit_weighted_shares(backed, registrations).scores[0, 0] >= 0.5
    for method in (bye, parse_method("bye-majority")):
        assert verified_assignment(method, backed, None, 1.0, frozenset(), registrations).reference_of(10) == 1
        assert verified_assignment(method, weak, None, 1.0, frozenset(), registrations).reference_of(10) is None
    # the lower half of the front (a look-alike 41 % shorter) is another object, however many votes it has
    low = PairRegistrations({10: front[front[:, 2] < 0.06], **new_boxes}, {1: L_SHAPE, **boxes})
    assert low.height_change(10, 1) > VOTED_VIEW_MAX_HEIGHT_CHANGE and low.misfit(10, 1, backed)
    assert verified_assignment(bye, backed, None, 1.0, frozenset(), low).reference_of(10) is None


def test_a_novelty_flagged_instance_whose_cloud_fits_the_object_of_most_of_its_votes_is_that_object():
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    plate = box_surface(np.array([-2.0, 1.0, 0.01]), np.array([0.15, 0.15, 0.01]), 3000, (0.8, 0.2, 0.2))
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 6 + [2] * 4)  # 10 is the moved L shape, its embeddings far from the bank's
    state.add_votes(11, [1] * 8 + [2] * 2)  # 11 is an added plate of the L's colour, voting for the L too
    new = {10: moved(L_SHAPE, yaw_motion(50.0, (0.5, -1.0, 0.0))), 11: plate}
    registrations = PairRegistrations(new, {1: L_SHAPE, 2: cube})
    assert fits_majority(state, registrations, 10) and not fits_majority(state, registrations, 11)
    bye, novel = parse_method("bye"), frozenset({10, 11})
    assert method_assignment(bye, state, None, 1.0, novel).matches == {}  # the novelty flags alone: both added
    for method in (bye, parse_method("bye-majority")):
        assignment = verified_assignment(method, state, None, 1.0, novel, registrations)
        assert assignment.matches == {10: 1} and 11 in assignment.unmatched_new_ids


def test_an_object_found_fitting_its_old_place_keeps_its_id_whatever_a_look_alike_took_of_its_votes():
    a, b = L_SHAPE, moved(L_SHAPE, yaw_motion(0.0, (2.0, 0.0, 0.0)))  # two look-alikes, both stayed put
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1, 1, 1, 2, 2], [0.1] * 5)  # 10 is 1, in place
    state.add_votes(11, [1] * 9 + [2], [0.1] * 10)  # 11 is 2, in place, but looks like 1 to the encoder
    state.add_votes(12, [3, 3, 3], [0.1] * 3)  # 12 is a box where 3 stood: another shape, no anchor
    reference = {1: a, 2: b, 3: L_SHAPE + [4, 0, 0, 0, 0, 0]}
    registrations = PairRegistrations({10: a[::2], 11: b[1::2], 12: cube}, reference)
    assert in_place_matches(state, registrations) == {10: 1, 11: 2}
    bye, majority = parse_method("bye"), parse_method("bye-majority")
    assert method_assignment(bye, state, None).matches == {10: 2, 11: 1, 12: 3}  # the votes alone swap them
    for method in (bye, majority):
        assert verified_assignment(method, state, None, 1.0, frozenset(), registrations).matches == {10: 1, 11: 2}


def test_an_object_fitting_another_objects_old_place_without_a_vote_for_it_is_not_that_object():
    plate = box_surface(np.array([1.0, 0.0, 0.01]), np.array([0.10, 0.05, 0.01]), 3000, (0.5, 0.5, 0.5))
    state = AssociationState([1, 2])
    state.add_votes(10, [2] * 10)  # 10 is 2, moved onto the spot where the similar flat 1 stood
    registrations = PairRegistrations({10: plate[::2]}, {1: plate[1::2], 2: moved(plate, yaw_motion(0.0, (2, 0, 0)))})
    assert registrations.motion(10, 1).overlap >= DEFAULT_MIN_OVERLAP  # it fits 1's old place
    assert in_place_matches(state, registrations) == {}
    state.add_votes(10, [1])  # one vote for 1: the shape in 1's place decides
    assert in_place_matches(state, registrations) == {10: 1}


def test_an_object_in_its_old_place_keeps_its_id_with_a_looser_fit_when_its_colours_agree():
    # the unmoved L shape seen from one side only, most of its few votes for a box elsewhere; four boxes around
    # it in both trials, so that each trial has enough clouds for the colour check
    seen = L_SHAPE[L_SHAPE[:, 1] < 2.04]
    boxes, new_boxes = four_boxes()
    registrations = PairRegistrations({10: seen, **new_boxes}, {1: L_SHAPE, **boxes})
    motion = registrations.motion(10, 1)
    assert IN_PLACE_MIN_OVERLAP <= motion.overlap < DEFAULT_MIN_OVERLAP
    assert registrations.colour_agreement(10, 1) >= IN_PLACE_MIN_COLOUR
    state = AssociationState([1, 2, 3, 4, 5])
    state.add_votes(10, [1] + [2] * 9)
    assert registrations.misfit(10, 1, state)  # elsewhere it would not fit: 0.1 of its votes back no partial view
    assert in_place_matches(state, registrations)[10] == 1
    assert verified_assignment(parse_method("bye"), state, None, 1.0, frozenset(), registrations).reference_of(10) == 1
    moved_away = PairRegistrations({10: moved(seen, yaw_motion(50.0, (0.5, -1.0, 0.0))), **new_boxes},
                                   {1: L_SHAPE, **boxes})
    assert 10 not in in_place_matches(state, moved_away)
    other_colour = np.hstack([seen[:, :3], np.tile((0.2, 0.3, 0.9), (len(seen), 1))])
    repainted = PairRegistrations({10: other_colour, **new_boxes}, {1: L_SHAPE, **boxes})
    assert 10 not in in_place_matches(state, repainted)  # another object of that shape, standing where 1 stood


def test_an_object_seen_from_more_sides_than_in_the_reference_trial_keeps_its_id(monkeypatch: pytest.MonkeyPatch):
    # the reference trial saw the L shape from one side only; the new trial saw all of it, moved, and most of its
    # votes went to a box that its own instance takes; four boxes in both trials, for the colour check
    boxes, new_boxes = four_boxes()
    whole = moved(L_SHAPE, yaw_motion(50.0, (0.5, -1.0, 0.0)))
    reference = {1: L_SHAPE[L_SHAPE[:, 1] < 2.03], **boxes}
    registrations = PairRegistrations({10: whole, **new_boxes}, reference)
    motion = registrations.motion(10, 1)
    assert motion.overlap < ALIKE_MIN_OVERLAP and not is_partial_view(motion)
    assert motion.reverse_fitness >= SEEN_MORE_FITNESS and motion.fitness >= SEEN_MORE_COVERAGE

    def votes(for_the_l: int) -> AssociationState:
        state = AssociationState([1, 2, 3, 4, 5])
        state.add_votes(10, [1] * for_the_l + [2] * (10 - for_the_l))
        return with_box_votes(state)

    bye = parse_method("bye")
    state = votes(3)
    assert not registrations.misfit(10, 1, state) and registrations.misfit(10, 1, votes(1))
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations).reference_of(10) == 1
    # a removed twin of the L, whole in the reference trial, with 1 of 20 votes: without the exemption from the
    # overlap bar, the pair with 1 would be turned away and the twin, fitting closely, would take the instance (an
    # added red box keeps both trials' colour balance)
    twin_state = AssociationState([1, 2, 3, 4, 5, 6])
    twin_state.add_votes(10, [1] * 5 + [6] + [2] * 14)
    with_box_votes(twin_state)
    twin_state.add_votes(16, [3] * 10)
    twin = moved(L_SHAPE, yaw_motion(0.0, (0.0, 3.0, 0.0)))
    red_box = box_surface(np.array([0.0, -3.0, 0.05]), np.array([0.05, 0.05, 0.05]), 2000, (0.8, 0.2, 0.2))
    with_twin = PairRegistrations({10: whole, 16: red_box, **new_boxes}, {**reference, 6: twin})
    assert verified_assignment(bye, twin_state, None, 1.0, frozenset(), with_twin).reference_of(10) == 1
    monkeypatch.setattr(open_world, "seen_from_more_sides", lambda motion, share, colour: False)
    assert verified_assignment(bye, twin_state, None, 1.0, frozenset(), with_twin).reference_of(10) == 6
    monkeypatch.undo()
    # so it does when 10 is novel (left out of the Hungarian, the clouds pair it), unless 10 stands where the
    # reference trial saw something no mask claimed; not with 1 vote in 10, nor when 1 is hidden in its old place
    assert verified_assignment(bye, state, None, 1.0, frozenset({10}), registrations).reference_of(10) == 1
    assert verified_assignment(bye, state, None, 1.0, frozenset({10}), registrations,
                               hidden_in_reference=frozenset({10})).reference_of(10) is None
    assert verified_assignment(bye, votes(1), None, 1.0, frozenset(), registrations).reference_of(10) is None
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations,
                               hidden=frozenset({1})).reference_of(10) is None
    # nor is an object of that shape in another colour the L
    repainted = np.hstack([whole[:, :3], np.tile((0.2, 0.3, 0.9), (len(whole), 1))])
    other = PairRegistrations({10: repainted, **new_boxes}, reference)
    assert verified_assignment(bye, state, None, 1.0, frozenset(), other).reference_of(10) is None


def test_an_object_glimpsed_in_a_few_frames_from_one_side_takes_its_left_over_id(monkeypatch: pytest.MonkeyPatch):
    # the moved L shape seen in 3 frames from its front only: its cloud lies on the reference cloud, covering 0.68;
    # the clause for views in the reference cloud's colours and height, which would also keep its id, left out
    monkeypatch.setattr(open_world, "voted_partial_view", lambda motion, share, colour, height_change: False)
    boxes, new_boxes = four_boxes()
    front = moved(L_SHAPE[L_SHAPE[:, 1] < 2.02], yaw_motion(50.0, (0.5, -1.0, 0.0)))
    registrations = PairRegistrations({10: front, **new_boxes}, {1: L_SHAPE, **boxes})
    motion = registrations.motion(10, 1)
    assert GLIMPSE_MIN_COVERAGE <= motion.reverse_fitness < MIN_PARTIAL_COVERAGE and not is_partial_view(motion)

    def votes(frames: int, for_the_l: int) -> AssociationState:
        state = AssociationState([1, 2, 3, 4, 5])
        for _ in range(frames):
            state.add_votes(10, [1] * for_the_l + [2] * (10 - for_the_l))
        return with_box_votes(state)

    bye = parse_method("bye")
    state = votes(3, 10)
    assert registrations.misfit(10, 1, state)
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations).reference_of(10) == 1
    # seen in more frames, a view this partial is another object; so it is with 0.8 of the votes
    for other in (votes(GLIMPSE_MAX_FRAMES + 1, 10), votes(3, 8)):
        assert verified_assignment(bye, other, None, 1.0, frozenset(), registrations).reference_of(10) is None


def test_an_object_whose_votes_went_elsewhere_takes_its_left_over_id_when_shape_colour_and_height_fit():
    # a moved L shape, all of its votes for a box that the box's own instance takes; four boxes in both trials,
    # for the colour check
    boxes, new_boxes = four_boxes()
    motion = yaw_motion(50.0, (0.5, -1.0, 0.0))
    state = AssociationState([1, 2, 3, 4, 5])
    state.add_votes(10, [2] * 10)
    with_box_votes(state)
    bye, majority = parse_method("bye"), parse_method("bye-majority")

    def reference_of_10(new_cloud: np.ndarray, novel: frozenset[int] = frozenset(), **kwargs) -> list[int | None]:
        registrations = PairRegistrations({10: new_cloud, **new_boxes}, {1: L_SHAPE, **boxes})
        return [verified_assignment(method, state, None, 1.0, novel, registrations, **kwargs).reference_of(10)
                for method in (bye, majority)]

    whole = moved(L_SHAPE[::2], motion)
    assert reference_of_10(whole) == [1, 1]
    assert reference_of_10(whole, novel=frozenset({10})) == [1, 1]  # its embeddings far from the bank, its cloud 1's
    # not when 1 is hidden in its old place, nor a twin 18 % taller, nor an object of that shape in another colour
    assert reference_of_10(whole, hidden=frozenset({1})) == [None, None]
    taller = moved(np.hstack([L_SHAPE[::2, :3] * [1.0, 1.0, 1.18], L_SHAPE[::2, 3:]]), motion)
    twin = PairRegistrations({10: taller, **new_boxes}, {1: L_SHAPE, **boxes})
    assert twin.motion(10, 1).overlap >= ALIKE_MIN_OVERLAP and twin.colour_agreement(10, 1) >= ALIKE_MIN_COLOUR
    assert twin.height_change(10, 1) > ALIKE_MAX_HEIGHT_CHANGE
    assert reference_of_10(taller) == [None, None]
    repainted = np.hstack([whole[:, :3], np.tile((0.2, 0.3, 0.9), (len(whole), 1))])
    assert reference_of_10(repainted) == [None, None]
    assert reference_of_10(taller, novel=frozenset({10})) == reference_of_10(repainted, novel=frozenset({10})) == [
        None, None]


def test_with_a_score_provider_an_object_whose_votes_went_elsewhere_takes_the_left_over_id_the_provider_chooses():
    # each trial saw another part of the moved L shape, so the clouds cover each other under the alike clause's bar;
    # all of its votes went to a box that the box's own instance takes; four boxes in both trials, for the colour check
    boxes, new_boxes = four_boxes()
    seen = moved(L_SHAPE[L_SHAPE[:, 1] < 2.08], yaw_motion(50.0, (0.5, -1.0, 0.0)))
    reference = {1: L_SHAPE[L_SHAPE[:, 0] > 0.95], **boxes}
    registrations = PairRegistrations({10: seen, **new_boxes}, reference)
    motion = registrations.motion(10, 1)
    assert PROVIDER_MIN_OVERLAP <= motion.overlap < ALIKE_MIN_OVERLAP and not is_partial_view(motion)
    state = AssociationState([1, 2, 3, 4, 5])
    state.add_votes(10, [2] * 10)
    with_box_votes(state)

    def provider_scores(first_choice_of_10: int) -> ScoreMatrix:
        scores = np.full((5, 5), 0.1)
        scores[0, first_choice_of_10 - 1] = 0.6
        for row in range(1, 5):
            scores[row, row] = 0.6
        return ScoreMatrix(np.array([10, 12, 13, 14, 15]), np.arange(1, 6), scores)

    with_provider, bye = parse_method("bye+appearance"), parse_method("bye")
    assert verified_assignment(with_provider, state, provider_scores(1), 0.15, frozenset(),
                               registrations).reference_of(10) == 1
    # not without a provider, nor when the provider prefers another object, nor in another colour
    assert verified_assignment(bye, state, None, 0.15, frozenset(), registrations).reference_of(10) is None
    assert verified_assignment(with_provider, state, provider_scores(3), 0.15, frozenset(),
                               registrations).reference_of(10) is None
    repainted = np.hstack([seen[:, :3], np.tile((0.2, 0.3, 0.9), (len(seen), 1))])
    other_colour = PairRegistrations({10: repainted, **new_boxes}, reference)
    assert verified_assignment(with_provider, state, provider_scores(1), 0.15, frozenset(),
                               other_colour).reference_of(10) is None


def test_an_object_hidden_in_its_old_place_keeps_its_id_from_a_moved_look_alike():
    config, evidence = PlaceCheckConfig(), PlaceEvidence()
    for _ in range(5):
        evidence.add(1, "occupied", None)  # an unmasked surface above 1's support: a cover over it
        evidence.add(2, "occupied", 11)  # instance 11 stands where 2 stood
        evidence.add(3, "free")
    for _ in range(config.min_hidden_frames):
        evidence.add(2, "occupied", None)
        evidence.add(3, "occupied", None)  # 3 of 8 frames: too few to say something hides there
    assert evidence.hidden_in_place(config) == {1}
    twin = moved(L_SHAPE, yaw_motion(0.0, (2.0, 0.0, 0.0)))
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 6 + [2] * 4)  # 10 is the twin 2, moved: the encoder cannot tell 1 from 2
    registrations = PairRegistrations({10: moved(twin, yaw_motion(70.0, (-1.0, 1.0, 0.0)))}, {1: L_SHAPE, 2: twin})
    bye = parse_method("bye")
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations).matches == {10: 1}
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations,
                               hidden=evidence.hidden_in_place(config)).matches == {10: 2}


def test_coarse_reference_views_give_the_verdicts_of_the_full_frames_and_survive_a_save(tmp_path):
    at_2m = box_surface(np.array([2.0, 0.0, 0.0]), np.array([0.05, 0.1, 0.1]), 500, (0.5, 0.5, 0.5))
    frames = [wall_frame(4.0, 0), wall_frame(1.95, 1, instance_id=7), wall_frame(1.95, 2), wall_frame(1.0, 3)]
    recorder = ReferenceViewRecorder(view_width_px=16)  # 64 px wide: every 4th pixel
    for frame in recorder.recorded(frames):
        assert coarse_view(frame, 16)[0].shape == (12, 16)
    recorder.views().save(tmp_path / "views.npz")
    views = ReferenceViews.load(tmp_path / "views.npz")
    full, coarse = PlaceChecker({1: at_2m}), PlaceChecker({1: at_2m})
    for frame, view in zip(frames, views.frames(), strict=True):
        assert coarse.frame_verdicts(view) == {key: (verdict, None if new_id is None else min(new_id, 1))
                                               for key, (verdict, new_id) in full.frame_verdicts(frame).items()}
    # past max_views, every second view goes and from then on every second frame is kept: frames 0-4 -> 0, 2, 4;
    # 6, 8 -> 0, 4, 8
    few = ReferenceViewRecorder(view_width_px=16, max_views=4)
    for stamp in range(10):
        few.add(wall_frame(1.0 + stamp, stamp))
    np.testing.assert_allclose(few.views().depth_m[:, 0, 0], [1.0, 5.0, 9.0])
    other_size = wall_frame(2.0)
    other_size.depth_m = other_size.depth_m[:, :32]  # half as wide: its coarse view would not stack
    recorder.add(other_size)
    assert recorder.skipped == 1 and len(recorder.views()) == len(frames)
    np.savez(tmp_path / "other.npz", depth_m=views.depth_m)
    with pytest.raises(ValueError, match="other.npz: not reference views"):
        ReferenceViews.load(tmp_path / "other.npz")


def test_an_instance_where_the_reference_trial_saw_an_unmasked_cover_takes_no_id_from_its_look_alike():
    """Instance 20 stands where every reference view showed an unmasked surface above the floor (a cover over it):
    most likely the object the reference trial never saw, so it yields the id of its look-alike 1 to the moved
    instance 21, which has fewer of its votes for it; uncontested, it keeps it (a moved object 1 placed where the
    cover stood)."""
    centre, half = np.array([1.0, 0.0, 0.05]), np.array([0.03, 0.03, 0.05])
    covered_box = box_surface(centre, half, 2000, (0.8, 0.2, 0.2))
    covered_box = covered_box[np.isclose(covered_box[:, 0], centre[0] - half[0])]  # the face the camera sees
    elsewhere = moved(covered_box, yaw_motion(0.0, (0.0, 0.6, 0.0)))  # out of the views
    recorder = ReferenceViewRecorder()
    config = PlaceCheckConfig()
    for _ in range(config.min_hidden_frames):
        recorder.add(floor_frame([(centre + [0.0, 0.0, 0.0025], half + 0.005)]))
    views = recorder.views()
    assert hidden_in_reference(views, {20: covered_box, 21: elsewhere}) == {20}
    free = ReferenceViewRecorder()
    for _ in range(config.min_hidden_frames):
        free.add(floor_frame([]))  # the place seen free: instance 20 arrived there
    assert hidden_in_reference(free.views(), {20: covered_box}) == frozenset()
    state = AssociationState([1, 2])
    state.add_votes(20, [1] * 10)
    state.add_votes(21, [1] * 7 + [2] * 3)
    reference = {1: moved(covered_box, yaw_motion(0.0, (0.0, -0.6, 0.0))), 2: moved(L_SHAPE, yaw_motion(0, (3, 0, 0)))}
    registrations = PairRegistrations({20: covered_box, 21: elsewhere}, reference)
    bye = parse_method("bye")
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations).matches == {20: 1}
    hidden = hidden_in_reference(views, registrations.new_clouds)
    assignment = verified_assignment(bye, state, None, 1.0, frozenset(), registrations, hidden_in_reference=hidden)
    assert assignment.matches == {21: 1}
    alone = state.restricted([20])
    assert verified_assignment(bye, alone, None, 1.0, frozenset(), registrations,
                               hidden_in_reference=hidden).matches == {20: 1}
    report = describe_changes(state, assignment, registrations, PlaceEvidence(), hidden_in_reference=hidden)
    assert report.objects[20].status == "added" and report.objects[20].hidden_in_reference
    payload = associations_payload(state, 5, 0, final=True, method="bye", assignment=assignment, changes=report)
    validate(payload, "associations")
    assert [o["hidden_in_reference"] for o in payload["objects"]] == [True, False]


def test_of_two_instances_with_near_equal_shares_for_one_object_the_better_fitting_cloud_takes_it():
    centre = L_SHAPE[:, :3].mean(axis=0)
    look_alike = np.hstack([(L_SHAPE[:, :3] - centre) * 1.1 + centre, L_SHAPE[:, 3:]])  # 10 % larger, same colour
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    state = AssociationState([1, 2])
    state.add_votes(10, [1] * 9 + [2])  # 10 is the moved L shape: 0.9 of its votes for 1
    state.add_votes(11, [1] * 29 + [2])  # 11 is an added look-alike elsewhere: 0.97 for 1
    new = {10: moved(L_SHAPE, yaw_motion(40.0, (1.0, -1.0, 0.0))),
           11: moved(look_alike, yaw_motion(-60.0, (-1.0, 1.0, 0.0)))}
    registrations = PairRegistrations(new, {1: L_SHAPE, 2: cube})
    bye = parse_method("bye")
    assert method_assignment(bye, state, None).matches == {11: 1, 10: 2}  # the shares alone
    right, wrong = registrations.motion(10, 1), registrations.motion(11, 1)
    assert wrong.overlap >= DEFAULT_MIN_OVERLAP  # the look-alike passes the geometric check
    assert fit_quality(right) > fit_quality(wrong)
    weighted = fit_weighted_shares(state, registrations)
    shares = state.probabilities()
    assert weighted.scores[0, 0] == pytest.approx(0.9 * fit_quality(right) ** FIT_WEIGHT_EXPONENT)
    assert weighted.scores[1, 1] == shares.scores[1, 1]  # 1 / 30: below the share that is registered
    verified = verified_assignment(bye, state, None, 1.0, frozenset(), registrations)
    assert verified.reference_of(10) == 1 and verified.reference_of(11) != 1


def test_of_two_twins_that_differ_only_in_height_the_one_of_the_reference_height_takes_their_id(
        monkeypatch: pytest.MonkeyPatch):
    # 1 is the L shape, 3 a cube; 11 is an added twin of 1, 18 % taller
    noisy = L_SHAPE.copy()
    noisy[:, :3] += np.random.default_rng(0).normal(0.0, 0.003, (len(L_SHAPE), 3))  # depth noise
    taller = np.hstack([L_SHAPE[:, :3] * [1.0, 1.0, 1.18], L_SHAPE[:, 3:]])
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    state = AssociationState([1, 3])
    state.add_votes(10, [1] * 6 + [3] * 4)  # 10 is the moved L shape: 0.6 of its votes for 1
    state.add_votes(11, [1] * 8 + [3] * 2)  # the twin: 0.8 for 1
    new = {10: moved(noisy, yaw_motion(40.0, (1.0, -1.0, 0.0))), 11: moved(taller, yaw_motion(-60.0, (-1.0, 1.0, 0.0)))}
    registrations = PairRegistrations(new, {1: L_SHAPE, 3: cube})
    right, wrong = registrations.motion(10, 1), registrations.motion(11, 1)
    assert min(right.overlap, wrong.overlap) >= DEFAULT_MIN_OVERLAP
    assert fit_quality(wrong) > 0.9 * fit_quality(right)  # the fits barely tell the twins apart
    change = registrations.height_change(11, 1, FIT_MIN_HEIGHT_M)
    assert change == pytest.approx(0.18, abs=0.01) and registrations.height_change(10, 1, FIT_MIN_HEIGHT_M) < 0.1
    weighted = fit_weighted_shares(state, registrations)
    assert weighted.scores[1, 0] == pytest.approx(0.8 * fit_quality(wrong) ** FIT_WEIGHT_EXPONENT * height_fit(change))
    bye = parse_method("bye")
    verified = verified_assignment(bye, state, None, 1.0, frozenset(), registrations)
    assert verified.matches == {10: 1}  # and the twin is "added"
    monkeypatch.setattr(open_world, "height_fit", lambda change: 1.0)
    assert verified_assignment(bye, state, None, 1.0, frozenset(), registrations).matches == {11: 1}
    # a flat object's height change is taken against FIT_MIN_HEIGHT_M: 2 and 2.5 cm tall dominoes are 10 % apart
    new_domino, reference_domino = (box_surface(np.zeros(3), np.array([0.05, 0.02, half_height]), 2000, (0.5, 0.5, 0.5))
                                    for half_height in (0.0125, 0.01))
    dominoes = PairRegistrations({10: new_domino}, {1: reference_domino})
    assert dominoes.height_change(10, 1) == pytest.approx(0.25, abs=0.02)
    assert dominoes.height_change(10, 1, FIT_MIN_HEIGHT_M) == pytest.approx(0.1, abs=0.01)


def test_of_two_twins_that_differ_only_in_size_the_one_fitting_at_the_reference_size_takes_it_when_heights_mislead(
        monkeypatch: pytest.MonkeyPatch):
    # reference 1: the L shape seen only above 3 cm (its foot occluded: 7 cm of its 10 cm height); 10 is the L shape
    # moved and seen whole, 11 an added twin 0.83 of its size (8.3 cm tall: nearer the occluded reference's height)
    base = np.array([1.04, 2.02, 0.0])
    smaller = np.hstack([(L_SHAPE[:, :3] - base) * 0.83 + base, L_SHAPE[:, 3:]])
    foot_occluded = L_SHAPE[L_SHAPE[:, 2] > 0.03]
    cube = box_surface(np.array([4.0, 0.0, 0.05]), np.array([0.05, 0.05, 0.05]), 3000, (0.5, 0.5, 0.5))
    new = {10: moved(L_SHAPE, yaw_motion(40.0, (1.0, -1.0, 0.0))),
           11: moved(smaller, yaw_motion(-60.0, (-1.0, 1.0, 0.0)))}
    registrations = PairRegistrations(new, {1: foot_occluded, 3: cube})
    assert registrations.height_change(10, 1, FIT_MIN_HEIGHT_M) > registrations.height_change(11, 1, FIT_MIN_HEIGHT_M)
    right, twin = registrations.size_gain(10, 1), registrations.size_gain(11, 1)
    assert right == 0.0 and twin > 0.08  # the whole object fits the occluded view best at its own size
    assert twin == size_gain(foot_occluded, new[11], registrations.motion(11, 1))
    state = AssociationState([1, 3])
    state.add_votes(10, [1] * 6 + [3] * 4)
    state.add_votes(11, [1] * 8 + [3] * 2)
    weighted = fit_weighted_shares(state, registrations)
    assert weighted.scores[1, 0] == pytest.approx(
        0.8 * fit_quality(registrations.motion(11, 1)) ** FIT_WEIGHT_EXPONENT
        * height_fit(registrations.height_change(11, 1, FIT_MIN_HEIGHT_M)) * size_fit(twin))
    bye = parse_method("bye")
    assert method_assignment(bye, state, None, shares=weighted).reference_of(10) == 1
    monkeypatch.setattr(open_world, "size_fit", lambda gain: 1.0)
    assert method_assignment(bye, state, None, shares=fit_weighted_shares(state, registrations)).reference_of(11) == 1


def test_an_excluded_pair_never_matches_and_its_row_needs_a_positive_score():
    state = AssociationState([1, 2])
    state.add_votes(10, [1, 1, 1, 1])
    state.add_votes(11, [2, 2, 2, 2])
    assert state.assign().matches == {10: 1, 11: 2}
    assert state.assign(excluded={(10, 1)}).matches == {11: 2}  # 10's only other pair (2, share 0) is taken
    assert state.assign(excluded={(11, 2)}).matches == {10: 1}  # 11 has no support for 1: the new-object option
    state.add_votes(11, [1])
    assert state.assign(excluded={(10, 1), (11, 2)}).matches == {11: 1}
    assert state.assign(excluded={(10, 1)}, min_score={11: float("inf")}).matches == {}


def test_with_a_provider_a_pair_without_votes_takes_no_id_in_the_open_world():
    state = AssociationState([1, 2, 3])
    state.add_votes(10, [1, 1, 1])
    state.add_votes(11, [2, 2, 2])
    state.add_votes(12, [2])  # an added object: a few votes for 2, none for 3, which it looks like
    appearance = ScoreMatrix(np.array([10, 11, 12]), np.array([1, 2, 3]),
                             np.array([[0.9, 0.1, 0.1], [0.1, 0.9, 0.1], [0.1, 0.1, 0.9]]))
    provider, no_clouds = parse_method("bye+appearance"), PairRegistrations({}, {})
    assert method_assignment(provider, state, appearance).matches == {10: 1, 11: 2, 12: 3}
    assert verified_assignment(provider, state, appearance, 1.0, frozenset(), no_clouds).matches == {10: 1, 11: 2}
