"""The open world beyond the paper's closed one: per new object, is it a reference object at all, did it move
(from where to where, with which rigid motion); per unmatched reference object, was it removed or just not seen.

One function, `describe_changes`, makes the report for `evaluate` and the association node alike:
- new instances whose novelty score is above the calibrated threshold (byenc_ros.novelty) take no reference
  id: status "added" (the assignment leaves them out, see methods.method_assignment; unless their clouds fit a
  reference object left without a match, `left_over_matches`); so do those whose cloud does not fit the cloud of
  the reference object they were matched to, in shape or in colour (`verified_assignment`); those standing where
  the reference trial saw something no mask claimed (`hidden_in_reference`: most likely there all along, unseen)
  yield their ids to any other instance that wants them;
- a matched pair is registered (byenc_ros.registration): status "moved" when the motion carries the reference
  centroid farther than `moved_threshold_m`, else "unchanged";
- an unmatched reference object is removed when the new trial looked at its old place and found it free, or
  filled by another matched object (byenc_ros.visibility), else unseen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from byenc_ros.association import Assignment, AssociationState, ScoreMatrix
from byenc_ros.methods import MIN_CLOUD_POINTS, Method, method_assignment, usable_clouds
from byenc_ros.novelty import NoveltyThreshold, novelty_score
from byenc_ros.registration import MAX_DISTANCE_M, RigidMotion, register, size_gain
from byenc_ros.scores import AppearanceScores, bhattacharyya
from byenc_ros.visibility import PlaceCheckConfig, PlaceEvidence

DEFAULT_MOVED_THRESHOLD_M = 0.10
# a match whose clouds cover each other less than this is another object (dev scenes 5102-5106, 5201-5205: true
# pairs 0.90-1.00; added objects matched to removed ones 0.05-0.87; at 320x240, 0.8 kept 2 more of 275 objects
# and lost 3 of 16 added ones to removed ids on scenes 7401-7408 and 7511-7515)
DEFAULT_MIN_OVERLAP = 0.88
# but a new cloud that lies on the reference cloud (fitness >= PARTIAL_VIEW_FITNESS) and covers at least
# MIN_PARTIAL_COVERAGE of it is a partial view of that object (the new trial saw fewer of its sides), when at least
# PARTIAL_VIEW_MIN_SHARE of its votes say so too (scenes 7401-7410, 7501-7504, 7511-7515, 7521-7523: four of the six
# true pairs below the overlap bar had fitness 0.98-1.00 and coverage 0.77-0.87; a small object on part of a larger
# one covers less of it, a larger look-alike has the lower fitness; fresh 7609: a pair with 2 % of the votes)
PARTIAL_VIEW_FITNESS = 0.97
MIN_PARTIAL_COVERAGE = 0.75
PARTIAL_VIEW_MIN_SHARE = 0.5
# and so is one that lies on the reference cloud less closely (fitness >= VOTED_VIEW_FITNESS), however little of it
# it covers, when VOTED_VIEW_MIN_SHARE of its votes say so, its colours agree at least VOTED_VIEW_MIN_COLOUR and its
# height (`cloud_height`) is the reference one's within VOTED_VIEW_MAX_HEIGHT_CHANGE (`voted_partial_view`); its
# share is then weighted by that fitness, not by the overlap and the size gain (`fit_weighted_shares`). 45 cached
# scenes 8734-8814: of the misfits with >= 90 % of their votes for one object, four true pairs, occluded, coverage
# 0.59-0.86, colours 0.97-0.99, heights 1-6 % apart (one had kept its id by another clause); the others, added
# objects voting for a look-alike, were >= 13 % apart in height, or had colours <= 0.87 or fitness <= 0.84, but one
# (an added look-alike, colours 0.93, heights 1 % apart, which kept no id). On those scenes `bye-majority` 697 -> 700,
# `bye` 704 -> 707, `bye+appearance` 705 -> 708 of 725 objects, no scene losing one; fresh 8823-8848 (26 scenes, 425
# objects): each method +1 (8829), no scene losing one
VOTED_VIEW_FITNESS = 0.9
VOTED_VIEW_MIN_SHARE = 0.9
VOTED_VIEW_MIN_COLOUR = 0.9
VOTED_VIEW_MAX_HEIGHT_CHANGE = 0.1
# nor is a match whose colours agree less than this (`PairRegistrations.colour_agreement`; dev scenes 7401-7408 and
# 7501-7503: true pairs 0.88-1.00, an added object of another colour matched to a removed one 0.18)
DEFAULT_MIN_COLOUR = 0.5
# the grey-world white balance of a trial's colours needs this many instance clouds (fewer: no colour check)
MIN_GREY_WORLD_CLOUDS = 5
# a new instance whose cloud fits a reference object's where that object stood (registered motion at most this)
# is that object (dev scenes: unmoved objects' motion <= 1.3 cm, moved objects' >= 28 cm)
IN_PLACE_MAX_M = 0.05
# and its cloud may fit it less closely there: overlap at least IN_PLACE_MIN_OVERLAP, with colours agreeing at least
# IN_PLACE_MIN_COLOUR (true in-place pairs below the overlap bar on 32 cached scenes: overlap 0.64-0.85, colours
# 0.98-1.00; the one other object voting for an old place it stood at: overlap 0.72, colours 0.80)
IN_PLACE_MIN_OVERLAP = 0.7
IN_PLACE_MIN_COLOUR = 0.9
# an instance left without an id whose cloud the reference cloud of an object left without one lies on (reverse
# fitness >= SEEN_MORE_FITNESS) and covers at least SEEN_MORE_COVERAGE of, with colours agreeing at least
# SEEN_MORE_MIN_COLOUR and at least SEEN_MORE_MIN_SHARE of its votes for it, is that object, seen from more sides
# than in the reference trial (`left_over_matches`; 32 cached scenes: 4 such true pairs, shares 0.24-0.41,
# reverse fitness 0.96-1.00, coverage 0.71-0.87; every other left-over pair with that share and fit had colours
# <= 0.79, or reverse fitness <= 0.95); nor is such a pair a misfit for the overlap bar (`seen_from_more_sides`;
# 108 cached scenes, 1854 objects: `bye` 1817 -> 1820, `bye+appearance` 1814 -> 1817, no scene losing one: fresh
# scene 8389, a toy prism with 67 % of its votes for itself, overlap 0.85, took an id with 5 % of them instead;
# fresh 8397-8436: no change)
SEEN_MORE_FITNESS = 0.96
SEEN_MORE_COVERAGE = 0.7
SEEN_MORE_MIN_COLOUR = 0.9
SEEN_MORE_MIN_SHARE = 0.2
# and so does such a pair when the instance was glimpsed: seen in at most GLIMPSE_MAX_FRAMES frames, its cloud lying on
# the reference cloud (fitness >= PARTIAL_VIEW_FITNESS) and covering at least GLIMPSE_MIN_COVERAGE of it, its colours
# agreeing (>= DEFAULT_MIN_COLOUR), GLIMPSE_MIN_SHARE of its votes for it (42 cached scenes: 3 such true pairs, 1-4
# frames, coverage 0.56-0.58, shares 0.97-1.00; the other left-over partial views with half of their votes had
# 25-85 frames)
GLIMPSE_MAX_FRAMES = 5
GLIMPSE_MIN_COVERAGE = 0.5
GLIMPSE_MIN_SHARE = 0.9
# and so does such a pair, with any votes or none, whose clouds cover each other at least ALIKE_MIN_OVERLAP, whose
# colours agree at least ALIKE_MIN_COLOUR and whose heights (`cloud_height`) differ by at most ALIKE_MAX_HEIGHT_CHANGE
# of the reference one's: the encoder sent its votes elsewhere, the clouds say it is that object (84 cached scenes,
# 1426 objects: `bye` 1384 -> 1395, no scene losing one, overlap 0.80-0.84 and colours 0.90-0.95 giving 1393-1396;
# 14 fresh scenes: 248 -> 249 of 254; the height check turned away all 4 other pairs of that overlap and colour,
# 19-86 % apart, and keeps `scale` twins, 15-20 % apart, from taking each other's left-over ids)
ALIKE_MIN_OVERLAP = 0.82
ALIKE_MIN_COLOUR = 0.9
ALIKE_MAX_HEIGHT_CHANGE = 0.1
# and, for a method with a score provider (`bye+appearance`), so does such a pair when the provider scores that
# reference object the highest of all for the instance and the clouds cover each other at least PROVIDER_MIN_OVERLAP
# with colours agreeing at least PROVIDER_MIN_COLOUR: the provider stands in for the votes the encoder sent elsewhere
# (30 scenes 8497-8526, 523 objects: of the left-over pairs of an instance and its provider's first choice, neither
# novel nor hidden, 3 true pairs with 0-73 % of their votes had overlaps 0.80-0.93 and colours 0.88-1.00; the other
# one, colours 0.79)
PROVIDER_MIN_OVERLAP = 0.78
PROVIDER_MIN_COLOUR = 0.85
MIN_HEIGHT_M = 1e-3  # the height a flat cloud is compared with
# a new instance standing where the reference trial saw something no mask claimed (`visibility.hidden_in_reference`)
# has its scores in the Hungarian times this: it yields its reference ids to any other instance that scores them
# (74 cached scenes: `bye` +2 objects with any weight of 0.01-0.5; taking no id at all lost 2 moved objects placed
# where the reference trial's cover stood, fresh scenes 8358 and 8361)
HIDDEN_IN_REFERENCE_WEIGHT = 0.05
# pairs with at least this vote share are registered, and their share weighted by how well their clouds fit
MIN_FIT_SHARE = 0.05
MIN_FIT_QUALITY = 1e-3  # a registered pair keeps a positive share, however poor its fit
# and the weight is the fit quality to this power (dev scenes 7601-7610, 8111-8115, 8211-8215, 378 objects: `bye`
# 367 right with the power 1, 369 with 1.5, 370 with 2 and 3, no scene losing an object)
FIT_WEIGHT_EXPONENT = 2.0
# and times exp(-(h / FIT_HEIGHT_SCALE)^2), h the pair's `height_change` against a reference height of at least
# FIT_MIN_HEIGHT_M: of two twins that differ only in size, the one of the reference cloud's height takes its id (the
# fits alone barely tell them apart: overlap 0.90-0.96 for the wrong twin against 0.97-1.00). Heights under 5 cm are
# mostly depth noise and a thin object's tilt, so their change is taken against 5 cm. 108 cached scenes (7601-7612,
# 8301-8396), 1854 objects: `bye` 1811 -> 1817, `bye+appearance` 1811 -> 1814, one scene losing an object (8317, a
# thin occluded object whose clouds are 38 % apart in height); the scale 0.2 gave 1814, the factor 1 - h 1815.
# Fresh 8397-8436 (40 scenes, 686 objects): `bye` 662 -> 663, a `scale` twin on 8430, no scene losing one
FIT_HEIGHT_SCALE = 0.3
FIT_MIN_HEIGHT_M = 0.05
# and times exp(-(g / FIT_SIZE_GAIN_SCALE)^2), g the pair's `size_gain` (how much better the reference cloud fits
# the new one scaled to another size than at its own): a cloud's height is only as complete as its views (scene
# 8449: three `scale` twins, the largest one's reference cloud 3.7 cm tall against 5.0 cm in the new trial, all
# three with the wrong ids), the fit at each size measures the part both clouds show. 30 cached scenes (8437-8466,
# 1166 registered pairs): gain 0 for half of the true pairs, <= 0.017 for 95 %, >= 0.05 for 2 %; `scale` twins
# median 0.11, >= 0.05 for 76 %; `bye` 514 -> 518 of 524, `bye+appearance` 516 -> 519, no scene losing an object.
# Fresh 8467-8486 (20 scenes, 327 objects): `bye` and `bye+appearance` 318 -> 319, a `scale` twin on 8482
FIT_SIZE_GAIN_SCALE = 0.05


@dataclass(frozen=True)
class ObjectChange:
    """What happened to one new instance (positions: world-frame centroids of the fused instance clouds)."""

    new_id: int
    reference_id: int | None
    status: str  # "unchanged" | "moved" | "added" | "unknown" (no fused cloud of it yet)
    position: np.ndarray | None
    reference_position: np.ndarray | None
    motion: RigidMotion | None
    novelty: float | None
    hidden_in_reference: bool = False  # where it stands, the reference trial saw something no mask claimed

    @property
    def moved(self) -> bool:
        return self.status == "moved"

    @property
    def displacement_m(self) -> float | None:
        if self.position is None or self.reference_position is None:
            return None
        return float(np.linalg.norm(self.position - self.reference_position))

    def to_payload(self) -> dict:
        """The open-world fields of the object's entry in the associations payload."""
        def point(p: np.ndarray | None) -> list[float] | None:
            return None if p is None else [float(v) for v in p]

        return {"status": self.status, "moved": self.moved, "displacement_m": self.displacement_m,
                "reference_position": point(self.reference_position), "position": point(self.position),
                "transform": None if self.motion is None else self.motion.to_payload(), "novelty": self.novelty,
                "hidden_in_reference": self.hidden_in_reference}


@dataclass(frozen=True)
class ChangeReport:
    objects: dict[int, ObjectChange]
    removed_reference_ids: tuple[int, ...]
    unseen_reference_ids: tuple[int, ...]


def novel_ids(state: AssociationState, novelty: NoveltyThreshold | None) -> frozenset[int]:
    """New instances whose novelty score says they are none of the reference objects (none without a threshold)."""
    if novelty is None:
        return frozenset()
    return frozenset(n for n in state.new_ids if novelty.is_new(novelty_score(state.observation_distances(n))))


class PairRegistrations:
    """Rigid motions of (new id, reference id) pairs, registered once each (None: a cloud is missing or small)."""

    def __init__(self, new_clouds: Mapping[int, np.ndarray], reference_clouds: Mapping[int, np.ndarray]):
        self.new_clouds, self.reference_clouds = new_clouds, reference_clouds
        self._motions: dict[tuple[int, int], RigidMotion | None] = {}
        self._colours: tuple[dict[int, np.ndarray], dict[int, np.ndarray]] | None = None
        self._heights: dict[tuple[bool, int], float] = {}
        self._size_gains: dict[tuple[int, int], float] = {}

    def motion(self, new_id: int, reference_id: int) -> RigidMotion | None:
        key = (int(new_id), int(reference_id))
        if key not in self._motions:
            new_cloud, reference_cloud = self.new_clouds.get(new_id), self.reference_clouds.get(reference_id)
            usable = (new_cloud is not None and reference_cloud is not None
                      and min(len(new_cloud), len(reference_cloud)) >= MIN_CLOUD_POINTS)
            self._motions[key] = register(reference_cloud, new_cloud) if usable else None
        return self._motions[key]

    def colour_agreement(self, new_id: int, reference_id: int) -> float | None:
        """Bhattacharyya coefficient of the pair's colour histograms, each trial white-balanced by its grey-world
        estimate (the colour term of byenc_ros.scores.AppearanceScores): 1 for the same colours, near 0 for
        others; None when a cloud is missing or small, or a trial has fewer than MIN_GREY_WORLD_CLOUDS clouds (a
        lone red object would be balanced to grey)."""
        if self._colours is None:
            appearance = AppearanceScores()
            usable = [usable_clouds(clouds) for clouds in (self.new_clouds, self.reference_clouds)]
            self._colours = ({}, {}) if min(map(len, usable)) < MIN_GREY_WORLD_CLOUDS else tuple(
                appearance.colour_histograms(clouds) for clouds in usable)
        new, reference = self._colours[0].get(int(new_id)), self._colours[1].get(int(reference_id))
        return None if new is None or reference is None else float(bhattacharyya(new[None], reference[None])[0, 0])

    def height_change(self, new_id: int, reference_id: int, min_height: float = MIN_HEIGHT_M) -> float:
        """|new height - reference height| / max(reference height, min_height) of the pair's clouds
        (`cloud_height`; objects stay upright)."""
        reference_height = self._height(False, reference_id)
        return abs(self._height(True, new_id) - reference_height) / max(reference_height, min_height)

    def size_gain(self, new_id: int, reference_id: int) -> float:
        """`registration.size_gain` of a registered pair, computed once."""
        key = (int(new_id), int(reference_id))
        if key not in self._size_gains:
            self._size_gains[key] = size_gain(self.reference_clouds[reference_id], self.new_clouds[new_id],
                                              self.motion(new_id, reference_id))
        return self._size_gains[key]

    def _height(self, new: bool, cloud_id: int) -> float:
        """`cloud_height` of a new (or reference) cloud, computed once."""
        key = (new, int(cloud_id))
        if key not in self._heights:
            self._heights[key] = cloud_height((self.new_clouds if new else self.reference_clouds)[cloud_id])
        return self._heights[key]

    def is_voted_partial_view(self, new_id: int, reference_id: int, share: float) -> bool:
        """Whether the registered pair's clouds cover each other less than the overlap bar, the new one lying on the
        reference one in its colours and height, with `share` of its votes for it (`voted_partial_view`)."""
        motion, colour = self.motion(new_id, reference_id), self.colour_agreement(new_id, reference_id)
        return (motion is not None and colour is not None and motion.overlap < DEFAULT_MIN_OVERLAP
                and voted_partial_view(motion, share, colour, self.height_change(new_id, reference_id)))

    def misfit(self, new_id: int, reference_id: int, state: AssociationState,
               min_overlap: float = DEFAULT_MIN_OVERLAP, min_colour: float = DEFAULT_MIN_COLOUR) -> bool:
        """Whether the pair's clouds show another object: their colours agree less than min_colour, or they cover
        each other less than min_overlap (another shape or size), the new cloud is no partial view of the
        reference one backed by PARTIAL_VIEW_MIN_SHARE of new_id's votes in `state` (`is_partial_view`) or by
        nearly all of them in its colours and height (`voted_partial_view`), and the new trial did not see more of
        it (`seen_from_more_sides`). False when a cloud is missing or small."""
        motion, colour = self.motion(new_id, reference_id), self.colour_agreement(new_id, reference_id)
        share = state.vote_share(new_id, reference_id)
        misshapen = (motion is not None and motion.overlap < min_overlap
                     and not (is_partial_view(motion) and share >= PARTIAL_VIEW_MIN_SHARE)
                     and not (colour is not None and seen_from_more_sides(motion, share, colour))
                     and not (colour is not None and voted_partial_view(motion, share, colour,
                                                                        self.height_change(new_id, reference_id))))
        return misshapen or (colour is not None and colour < min_colour)


def seen_from_more_sides(motion: RigidMotion, share: float, colour: float) -> bool:
    """Whether the reference cloud lies on the registered new one and covers most of it (SEEN_MORE_FITNESS,
    SEEN_MORE_COVERAGE), in the same colours and backed by the votes (SEEN_MORE_MIN_COLOUR, SEEN_MORE_MIN_SHARE):
    the new trial saw more of the object."""
    return (share >= SEEN_MORE_MIN_SHARE and motion.reverse_fitness >= SEEN_MORE_FITNESS
            and motion.fitness >= SEEN_MORE_COVERAGE and colour >= SEEN_MORE_MIN_COLOUR)


def cloud_height(cloud: np.ndarray) -> float:
    """Vertical extent of a world-frame cloud between its 2nd and 98th percentile of z [m] (robust to a stray
    point of depth noise)."""
    low, high = np.percentile(cloud[:, 2], [2.0, 98.0])
    return float(high - low)


def is_partial_view(motion: RigidMotion, min_coverage: float = MIN_PARTIAL_COVERAGE) -> bool:
    """Whether the registered new cloud lies on the reference cloud (fitness >= PARTIAL_VIEW_FITNESS) and covers
    at least min_coverage of it (reverse fitness): the same object seen from fewer sides."""
    return motion.fitness >= PARTIAL_VIEW_FITNESS and motion.reverse_fitness >= min_coverage


def voted_partial_view(motion: RigidMotion, share: float, colour: float, height_change: float) -> bool:
    """Whether the new cloud lies on the reference cloud (VOTED_VIEW_FITNESS), in its colours and height
    (VOTED_VIEW_MIN_COLOUR, VOTED_VIEW_MAX_HEIGHT_CHANGE), backed by nearly all the votes (VOTED_VIEW_MIN_SHARE):
    the object seen from fewer sides, however little of it the view covers."""
    return (share >= VOTED_VIEW_MIN_SHARE and motion.fitness >= VOTED_VIEW_FITNESS
            and colour >= VOTED_VIEW_MIN_COLOUR and height_change <= VOTED_VIEW_MAX_HEIGHT_CHANGE)


def one_to_one(candidates: list[tuple[float | tuple[float, ...], int, int]]) -> dict[int, int]:
    """(score, new id, reference id) candidates -> new id -> reference id, the higher score first (a tuple: by its
    first value, ties by the next), each id once."""
    matches: dict[int, int] = {}
    for _, new_id, reference_id in sorted(candidates, reverse=True):
        if new_id not in matches and reference_id not in matches.values():
            matches[new_id] = reference_id
    return matches


def fits_majority(state: AssociationState, registrations: PairRegistrations, new_id: int,
                  min_overlap: float = DEFAULT_MIN_OVERLAP) -> bool:
    """Whether new_id's cloud fits that of the reference object most of its votes are for: registered, no
    `PairRegistrations.misfit` (False without votes or a usable cloud)."""
    reference_id = state.majority(new_id)
    return (reference_id is not None and registrations.motion(new_id, reference_id) is not None
            and not registrations.misfit(new_id, reference_id, state, min_overlap))


def unvoted_pairs(state: AssociationState) -> set[tuple[int, int]]:
    """(new id, reference id) pairs without a single vote."""
    shares = state.probabilities()
    rows, cols = np.nonzero(shares.scores <= 0)
    return {(int(shares.new_ids[r]), int(shares.reference_ids[c])) for r, c in zip(rows, cols, strict=True)}


def in_place_matches(state: AssociationState, registrations: PairRegistrations,
                     min_overlap: float = DEFAULT_MIN_OVERLAP) -> dict[int, int]:
    """New instances found standing where a reference object stood, their clouds fitting (registered motion <=
    IN_PLACE_MAX_M; no `PairRegistrations.misfit`, or overlap >= IN_PLACE_MIN_OVERLAP with colours agreeing >=
    IN_PLACE_MIN_COLOUR) and at least one of their votes for it: new id -> reference id. The lower overlap bar: the
    two trials often see an unmoved object from other sides (scene 7601: a half-occluded lego seen in 4 frames, 10 %
    of its votes for itself, overlap 0.82; 8303, 8309: 0.78 and 0.75, the reference trial saw 52-54 points of it).
    A reference object fitted in place by two new instances, or a new instance fitting two, keeps the better
    overlap. The vote: a moved flat jenga block landed where a flat object of another shape had stood and
    fitted it (fresh scene 5804, overlap 0.95, 3.9 cm) with none of its 1470 votes for it; on 41 other scenes every
    right in-place pair had at least 5 votes."""
    centres = {r: c[:, :3].mean(axis=0) for r, c in registrations.reference_clouds.items()}
    fits = []
    for new_id in state.new_ids:
        cloud = registrations.new_clouds.get(new_id)
        if cloud is None:
            continue
        centre = cloud[:, :3].mean(axis=0)
        voted = state.tally(new_id)
        for reference_id, reference_centre in centres.items():
            if reference_id not in voted or np.linalg.norm(centre - reference_centre) > 4.0 * IN_PLACE_MAX_M:
                continue  # no vote for it, or too far (partial views shift centroids, hence 4x)
            motion = registrations.motion(new_id, reference_id)
            if motion is None or motion.moved_distance(reference_centre) > IN_PLACE_MAX_M:
                continue
            colour = registrations.colour_agreement(new_id, reference_id)
            loose_fit = (motion.overlap >= IN_PLACE_MIN_OVERLAP and colour is not None
                         and colour >= IN_PLACE_MIN_COLOUR)
            if loose_fit or not registrations.misfit(new_id, reference_id, state, min_overlap):
                fits.append((motion.overlap, new_id, reference_id))
    return one_to_one(fits)


def left_over_matches(state: AssociationState, registrations: PairRegistrations, assignment: Assignment,
                      hidden_in_reference: frozenset[int], hidden: frozenset[int],
                      other: ScoreMatrix | None = None) -> dict[int, int]:
    """Pairs of a new instance and a reference object that `assignment` both left without a match, whose clouds
    fit as one object seen from other sides than the overlap bar allows for (the constants SEEN_MORE_* and
    GLIMPSE_*): the reference cloud lies on the new one and covers most of it, the new trial having seen more of
    the object (fresh scene 8315: a duck, 821 points against 156, overlap 0.71, 25 % of its votes for itself); or
    the instance was glimpsed in a few frames, its cloud lying on part of the reference one (scene 8327: a toy cube
    seen in 4 frames, covering 0.58 of its reference cloud, 97 % of its votes for it); or, with any votes or none,
    the clouds cover each other nearly as well as the overlap bar asks, in the same colours and height (ALIKE_*;
    fresh scene 8341: a moved object with none of its 240 votes for itself, overlap 0.95, colours 0.96); or, with a
    provider's scores `other`, the provider scores the object the highest of all for the instance and the clouds
    nearly fit in the same colours (PROVIDER_*; scene 8510: a thin occluded `scale` twin with none of its votes for
    itself, overlap 0.93, colours 1.00, heights 29 % apart). new id -> reference id, the larger vote share first,
    then the larger overlap. Novel instances take part: their embeddings are far from the bank, their clouds say
    which object they are (scenes 8634, 8635, 8646, 8682, none used to design this: four objects with 6-40 % of
    their votes for themselves, overlaps 0.88-0.96, colours 0.85-1.00, had been called added); instances in
    hidden_in_reference (`visibility.hidden_in_reference`) and hidden reference objects do not."""
    free = set(assignment.unmatched_reference_ids) - hidden
    provider_choice = {} if other is None else {
        int(new_id): int(other.reference_ids[np.argmax(row)])
        for new_id, row in zip(other.new_ids, other.scores, strict=True) if row.max() > 0}
    candidates = []
    for new_id in assignment.unmatched_new_ids:
        if new_id in hidden_in_reference:
            continue
        glimpsed = state.observations(new_id) <= GLIMPSE_MAX_FRAMES
        for reference_id in free:
            share = state.vote_share(new_id, reference_id)
            colour = registrations.colour_agreement(new_id, reference_id)
            if colour is None or colour < DEFAULT_MIN_COLOUR:
                continue
            alike_colour_and_height = (colour >= ALIKE_MIN_COLOUR
                                       and registrations.height_change(new_id, reference_id) <= ALIKE_MAX_HEIGHT_CHANGE)
            chosen_by_provider = provider_choice.get(new_id) == reference_id and colour >= PROVIDER_MIN_COLOUR
            if share < SEEN_MORE_MIN_SHARE and not alike_colour_and_height and not chosen_by_provider:
                continue  # no clause can hold: spare the registration
            motion = registrations.motion(new_id, reference_id)
            if motion is None:
                continue
            seen_more = seen_from_more_sides(motion, share, colour)
            seen_less = (glimpsed and share >= GLIMPSE_MIN_SHARE and is_partial_view(motion, GLIMPSE_MIN_COVERAGE))
            alike = alike_colour_and_height and motion.overlap >= ALIKE_MIN_OVERLAP
            provider_fit = chosen_by_provider and motion.overlap >= PROVIDER_MIN_OVERLAP
            if seen_more or seen_less or alike or provider_fit:
                candidates.append(((share, motion.overlap), new_id, reference_id))
    return one_to_one(candidates)


def fit_quality(motion: RigidMotion, partial: bool = False) -> float:
    """How well a registered pair's clouds fit, in (0, 1]: their overlap (partial: the fitness, the share of the new
    cloud on the reference one) times 1 - inlier rmse / MAX_DISTANCE_M."""
    cover = motion.fitness if partial else motion.overlap
    return max(cover * (1.0 - motion.rmse / MAX_DISTANCE_M), MIN_FIT_QUALITY)


def height_fit(height_change: float) -> float:
    """How well a registered pair's heights agree, in (0, 1]: exp(-(height_change / FIT_HEIGHT_SCALE)^2)."""
    return math.exp(-((height_change / FIT_HEIGHT_SCALE) ** 2))


def size_fit(gain: float) -> float:
    """How well a registered pair's sizes agree, in (0, 1]: exp(-(size gain / FIT_SIZE_GAIN_SCALE)^2)."""
    return math.exp(-((gain / FIT_SIZE_GAIN_SCALE) ** 2))


def fit_weighted_shares(state: AssociationState, registrations: PairRegistrations,
                        min_share: float = MIN_FIT_SHARE) -> ScoreMatrix:
    """A_BYE with every vote share of at least min_share multiplied by its pair's `height_fit`, `size_fit` and
    `fit_quality` to the power FIT_WEIGHT_EXPONENT (pairs that cannot be registered, or with smaller shares, as
    they are). Two new instances that vote for one reference object with near-equal shares are told apart by
    which cloud fits it: fresh scene 5501, an added look-alike of a lego took the lego's id with 0.96 of its votes
    against the moved lego's 0.91, while the lego fits its reference cloud better (overlap 0.98 vs 0.95, rmse 0.53
    vs 0.70 cm); with the weights it keeps its id. So are `scale` twins, by their heights and by the size their
    clouds fit best at: fresh scene 8389, a twin the reference trial never saw, 17 % taller, took its twin's id
    with 81 % of its votes against the twin's 51 %. A `voted_partial_view` (a view of fewer sides, nearly all its votes
    for the object) is weighted by how much of the view lies on the reference cloud (`fit_quality`'s partial),
    without the size gain: the overlap and the size of a partial view measure how little of the object it shows."""
    shares = state.probabilities()
    weighted = shares.scores.copy()
    for row, new_id in enumerate(shares.new_ids.tolist()):
        for col in np.flatnonzero(weighted[row] >= min_share):
            reference_id = int(shares.reference_ids[col])
            motion = registrations.motion(new_id, reference_id)
            if motion is None:
                continue
            partial = registrations.is_voted_partial_view(new_id, reference_id, float(weighted[row, col]))
            weighted[row, col] *= (fit_quality(motion, partial) ** FIT_WEIGHT_EXPONENT
                                   * height_fit(registrations.height_change(new_id, reference_id, FIT_MIN_HEIGHT_M))
                                   * (1.0 if partial else size_fit(registrations.size_gain(new_id, reference_id))))
    return ScoreMatrix(shares.new_ids, shares.reference_ids, weighted)


def yielding(scores: ScoreMatrix, new_ids: frozenset[int]) -> ScoreMatrix:
    """The scores with the rows of new_ids times HIDDEN_IN_REFERENCE_WEIGHT: in the Hungarian they give way to any
    other instance that also scores their reference objects, and keep them when none does."""
    rows = np.isin(scores.new_ids, list(new_ids))[:, None]
    return ScoreMatrix(scores.new_ids, scores.reference_ids,
                       np.where(rows, HIDDEN_IN_REFERENCE_WEIGHT * scores.scores, scores.scores))


def _with_matches(assignment: Assignment, matches: Mapping[int, int]) -> Assignment:
    """The assignment with some pairs set (their new and reference ids taken by nobody else)."""
    matches = {n: r for n, r in matches.items() if n in assignment.new_ids}
    kept = {n: r for n, r in assignment.matches.items() if n not in matches and r not in set(matches.values())}
    merged = {**kept, **matches}
    return replace(assignment, matches=merged,
                   unmatched_new_ids=tuple(n for n in assignment.new_ids if n not in merged),
                   unmatched_reference_ids=tuple(r for r in assignment.reference_ids if r not in set(merged.values())))


def verified_assignment(method: Method, state: AssociationState, other: ScoreMatrix | None, weight: float,
                        novel: frozenset[int], registrations: PairRegistrations,
                        min_overlap: float = DEFAULT_MIN_OVERLAP, rounds: int = 4,
                        hidden: frozenset[int] = frozenset(),
                        hidden_in_reference: frozenset[int] = frozenset()) -> Assignment:
    """The method's assignment, with the geometric check of each match: a pair whose clouds do not cover each
    other (registration overlap below min_overlap: another shape or size; unless the new cloud is a partial view of
    the reference one, backed by most of its votes) or whose colours do not agree
    (`PairRegistrations.misfit`) may not match, and the assignment is made again (the new instance may then take
    another reference object, or none: "added"). With a provider, a pair without a single vote may not match
    either: a provider's score alone makes no id (an added object that looks like a removed one would take its id;
    dev and fresh open scenes: added F1 0.89 -> 0.93).
    An object found in its old place (`in_place_matches`) keeps its id however few of its votes it has, if any:
    a look-alike elsewhere can take most of its votes (fresh scene 5401: two unmoved look-alikes swapped by the
    Hungarian). Nor is a new instance novel whose cloud fits the reference object most of its votes are for
    (`fits_majority`): the shapes and colours outweigh the embedding distance (scene 7602: a teddy, 56 % of its
    votes for itself, a partial view of its reference cloud, colour 0.99, novelty score 1.15x the threshold).
    Nor does a reference object in `hidden` (`PlaceEvidence.hidden_in_place`: its old place shows something no mask
    claims, a cover or an object the segmenter missed) take a new instance that is not in its place: it is most
    likely still there (scenes 7609, 8212, 8213: a moved look-alike took the id of the object covered in the new
    trial, with 46-62 % of its votes).
    The Hungarian's A_BYE is `fit_weighted_shares`: of two instances with near-equal shares for one reference
    object, the one whose cloud fits it better takes it. Last, an instance (novel or not) and a reference object
    both left without a match pair up when their clouds show the object from more sides, or the instance was
    glimpsed in a few frames from one side, or their clouds fit in shape, colour and height whatever the votes say,
    or (with a provider's scores `other`) the provider scores the object first for the instance and their clouds
    nearly fit (`left_over_matches`).
    A new instance in `hidden_in_reference` (byenc_ros.visibility.hidden_in_reference: where it stands, the
    reference trial saw something no mask claimed) is most likely the object the reference trial could not see:
    it yields its reference ids to any other instance that scores them (`yielding`; scenes 8325, 8338: the
    look-alike of a moved object, under a cover in the reference trial, took the moved object's id with 48-100 %
    of its votes), keeping one only uncontested (fresh scenes 8358, 8361: a moved object placed where the
    reference trial's cover stood). It takes no in-place or left-over match."""
    in_place = {n: r for n, r in in_place_matches(state, registrations, min_overlap).items()
                if n not in hidden_in_reference}
    taken = set(in_place.values()) | set(hidden)
    pinned = {(n, r) for n in state.new_ids for r in state.reference_ids
              if (n in in_place or r in taken) and in_place.get(n) != r}
    novel = frozenset(n for n in novel - set(in_place) if not fits_majority(state, registrations, n, min_overlap))
    unvoted = unvoted_pairs(state) - set(in_place.items()) if method.votes and method.provider else set()
    shares = fit_weighted_shares(state, registrations) if method.votes and method.name != "bye-majority" else None
    if shares is not None and hidden_in_reference:
        shares = yielding(shares, hidden_in_reference)
        other = None if other is None else yielding(other, hidden_in_reference)
    misfits: set[tuple[int, int]] = set()
    for _ in range(rounds):
        assignment = method_assignment(method, state, other, weight, novel, unvoted | misfits | pinned, shares)
        found = {(new_id, reference_id) for new_id, reference_id in assignment.matches.items()
                 if registrations.misfit(new_id, reference_id, state, min_overlap)}
        if not found:
            break
        misfits |= found
    else:  # still unsettled after `rounds`: every instance with a misfit takes the new-object option
        assignment = method_assignment(method, state, other, weight, novel | {new_id for new_id, _ in misfits},
                                       unvoted | misfits | pinned, shares)
    assignment = _with_matches(assignment, in_place)
    return _with_matches(assignment, left_over_matches(state, registrations, assignment,
                                                       hidden_in_reference, hidden, other))


def describe_changes(
    state: AssociationState,
    assignment: Assignment,
    registrations: PairRegistrations,
    evidence: PlaceEvidence,
    moved_threshold_m: float = DEFAULT_MOVED_THRESHOLD_M,
    place_config: PlaceCheckConfig = PlaceCheckConfig(),
    hidden_in_reference: frozenset[int] = frozenset(),
) -> ChangeReport:
    """The open-world report of an assignment (see the module docstring); hidden_in_reference: the new instances
    whose place the reference trial saw covered (byenc_ros.visibility.hidden_in_reference)."""
    objects = {}
    for new_id in assignment.new_ids:
        reference_id = assignment.reference_of(new_id)
        new_cloud = registrations.new_clouds.get(new_id)
        reference_cloud = registrations.reference_clouds.get(reference_id)
        position = None if new_cloud is None else new_cloud[:, :3].mean(axis=0).astype(np.float64)
        reference_position = None if reference_cloud is None else reference_cloud[:, :3].mean(axis=0).astype(np.float64)
        motion = None
        if reference_id is None:
            status = "added"
        else:
            motion = registrations.motion(new_id, reference_id)
            distance = (motion.moved_distance(reference_position) if motion is not None
                        else None if position is None or reference_position is None
                        else float(np.linalg.norm(position - reference_position)))
            status = "unknown" if distance is None else "moved" if distance > moved_threshold_m else "unchanged"
        objects[new_id] = ObjectChange(new_id, reference_id, status, position, reference_position, motion,
                                       novelty_score(state.observation_distances(new_id)),
                                       new_id in hidden_in_reference)
    unmatched = assignment.unmatched_reference_ids
    matched = set(assignment.matches)
    removed = tuple(r for r in unmatched if evidence.removed(r, place_config, matched))
    return ChangeReport(objects, removed, tuple(r for r in unmatched if r not in removed))
