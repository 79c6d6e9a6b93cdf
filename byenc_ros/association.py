"""Object association (paper Sec. IV-E): running kNN vote tallies, vote-share probabilities,
majority ids, and a Hungarian assignment on A = A_BYE + w * A_other.

Rows (new ids) and columns (reference ids) are always sorted by id, so the same votes and scores
give the same assignment offline and live.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment


def _unique_ids(ids: Sequence[int] | np.ndarray, what: str) -> np.ndarray:
    array = np.asarray(ids)
    if array.ndim != 1 or (array.size and not np.issubdtype(array.dtype, np.integer)):
        raise ValueError(f"{what} must be a 1-D sequence of integers, got {ids!r}")
    array = array.astype(np.int64)
    if len(np.unique(array)) != len(array):
        raise ValueError(f"{what} contain duplicates: {array.tolist()}")
    if (array < 1).any():
        raise ValueError(f"{what} must be >= 1 (0 means no instance), got {array.tolist()}")
    return array


SUPPORTED = 1e-9  # the "new object" option of a row with excluded pairs: any pair with a positive score beats it


@dataclass(frozen=True)
class ScoreMatrix:
    """Scores (n_new, n_ref) between new instances (rows) and reference instances (columns).

    Unpacks as (new_ids, reference_ids, scores)."""

    new_ids: np.ndarray
    reference_ids: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        new_ids = _unique_ids(self.new_ids, "new ids")
        reference_ids = _unique_ids(self.reference_ids, "reference ids")
        scores = np.array(self.scores, dtype=np.float64, copy=True)
        if scores.size == 0:
            scores = scores.reshape(len(new_ids), len(reference_ids))
        if scores.shape != (len(new_ids), len(reference_ids)):
            raise ValueError(
                f"scores {scores.shape} do not match {len(new_ids)} new x {len(reference_ids)} reference ids"
            )
        if not np.isfinite(scores).all():
            raise ValueError("score matrix contains NaN or inf")
        object.__setattr__(self, "new_ids", new_ids)
        object.__setattr__(self, "reference_ids", reference_ids)
        object.__setattr__(self, "scores", scores)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.new_ids, self.reference_ids, self.scores))

    def aligned(self, new_ids: np.ndarray, reference_ids: np.ndarray) -> np.ndarray:
        """Scores re-indexed to the given ids; pairs this matrix does not cover score 0."""
        out = np.zeros((len(new_ids), len(reference_ids)), dtype=np.float64)
        rows = {int(i): r for r, i in enumerate(self.new_ids)}
        cols = {int(i): c for c, i in enumerate(self.reference_ids)}
        dst_rows = [r for r, i in enumerate(new_ids) if int(i) in rows]
        dst_cols = [c for c, i in enumerate(reference_ids) if int(i) in cols]
        src_rows = [rows[int(new_ids[r])] for r in dst_rows]
        src_cols = [cols[int(reference_ids[c])] for c in dst_cols]
        out[np.ix_(dst_rows, dst_cols)] = self.scores[np.ix_(src_rows, src_cols)]
        return out


@dataclass(frozen=True)
class Assignment:
    """Result of AssociationState.assign: the combined matrix A and the Hungarian matches."""

    new_ids: tuple[int, ...]
    reference_ids: tuple[int, ...]
    scores: np.ndarray
    matches: dict[int, int]
    unmatched_new_ids: tuple[int, ...]
    unmatched_reference_ids: tuple[int, ...]

    def reference_of(self, new_id: int) -> int | None:
        return self.matches.get(int(new_id))

    def score_of(self, new_id: int) -> float:
        """Combined score A of new_id's match; 0.0 when it is unmatched."""
        reference_id = self.matches.get(int(new_id))
        if reference_id is None:
            return 0.0
        return float(self.scores[self.new_ids.index(int(new_id)), self.reference_ids.index(reference_id)])


class AssociationState:
    """Running per-new-instance tallies of the reference ids among its observations' k neighbours."""

    def __init__(self, reference_ids: Sequence[int] | np.ndarray) -> None:
        unique = np.unique(np.asarray(reference_ids, dtype=np.int64))
        self._reference_ids = _unique_ids(unique, "reference ids")
        if len(self._reference_ids) == 0:
            raise ValueError("at least one reference id is needed")
        self._counts: dict[int, np.ndarray] = {}
        self._observations: dict[int, int] = {}
        self._distances: dict[int, list[float]] = {}

    @property
    def reference_ids(self) -> tuple[int, ...]:
        return tuple(self._reference_ids.tolist())

    @property
    def new_ids(self) -> tuple[int, ...]:
        """Sorted ids of the new instances that have had at least one observation."""
        return tuple(sorted(self._counts))

    def add_votes(self, new_id: int, neighbour_reference_ids: Sequence[int] | np.ndarray,
                  distances: Sequence[float] | np.ndarray | None = None) -> None:
        """Count one observation of new_id whose k nearest bank entries have these reference ids (and lie at
        these embedding distances, kept as their mean for the novelty score)."""
        new_id = int(new_id)
        if new_id < 1:
            raise ValueError(f"new id must be >= 1 (0 means no instance), got {new_id}")
        neighbours = np.asarray(neighbour_reference_ids, dtype=np.int64)
        if neighbours.ndim != 1:
            raise ValueError(f"neighbour ids of one observation must be 1-D, got shape {neighbours.shape}")
        columns = np.searchsorted(self._reference_ids, neighbours)
        known = (columns < len(self._reference_ids)) & (
            self._reference_ids[np.minimum(columns, len(self._reference_ids) - 1)] == neighbours
        )
        if not known.all():
            raise ValueError(f"unknown reference ids in votes for new id {new_id}: {neighbours[~known].tolist()}")
        counts = self._counts.setdefault(new_id, np.zeros(len(self._reference_ids), dtype=np.int64))
        counts += np.bincount(columns, minlength=len(self._reference_ids))
        self._observations[new_id] = self._observations.get(new_id, 0) + 1
        if distances is not None and len(distances):
            self._distances.setdefault(new_id, []).append(float(np.mean(np.asarray(distances, np.float64))))

    def merge(self, old_id: int, new_id: int) -> None:
        """Count every observation of old_id as one of new_id (two instances found to be one object)."""
        old_id, new_id = int(old_id), int(new_id)
        if old_id not in self._counts:
            return
        counts = self._counts.setdefault(new_id, np.zeros(len(self._reference_ids), dtype=np.int64))
        counts += self._counts.pop(old_id)
        self._observations[new_id] = self._observations.get(new_id, 0) + self._observations.pop(old_id)
        self._distances.setdefault(new_id, []).extend(self._distances.pop(old_id, []))

    def tracked(self, merges: Mapping[int, int], kept: Collection[int]) -> AssociationState:
        """A copy with each merged-away instance's tallies counted as its survivor's, holding only the kept
        instances (a per-frame map's merges and ghosts, byenc_ros.mask_tracking)."""
        merged = self.restricted(self._counts)
        for old, new in merges.items():
            merged.merge(old, new)
        return merged.restricted(kept)

    def restricted(self, new_ids: Collection[int]) -> AssociationState:
        """A copy holding only the tallies of these new instances."""
        kept = AssociationState(self._reference_ids)
        for new_id in set(map(int, new_ids)) & set(self._counts):
            kept._counts[new_id] = self._counts[new_id].copy()
            kept._observations[new_id] = self._observations[new_id]
            if new_id in self._distances:
                kept._distances[new_id] = list(self._distances[new_id])
        return kept

    def observations(self, new_id: int) -> int:
        """Number of observations of new_id counted so far (0 if never seen)."""
        return self._observations.get(int(new_id), 0)

    def observation_distances(self, new_id: int) -> list[float]:
        """Mean kNN embedding distance of each observation of new_id that came with distances."""
        return list(self._distances.get(int(new_id), []))

    def tally(self, new_id: int) -> dict[int, int]:
        """{reference id: votes} with the non-zero counts of new_id, by reference id ({} if never seen)."""
        counts = self._counts.get(int(new_id))
        if counts is None:
            return {}
        return {int(self._reference_ids[c]): int(counts[c]) for c in np.flatnonzero(counts)}

    def vote_share(self, new_id: int, reference_id: int) -> float:
        """Share of new_id's votes that went to reference_id (0 without votes)."""
        tally = self.tally(new_id)
        return tally.get(int(reference_id), 0) / max(sum(tally.values()), 1)

    def majority(self, new_id: int) -> int | None:
        """Reference id with the most votes (ties: the lowest id); None without votes."""
        counts = self._counts.get(int(new_id))
        if counts is None or counts.sum() == 0:
            return None
        return int(self._reference_ids[int(np.argmax(counts))])

    def probabilities(self) -> ScoreMatrix:
        """A_BYE: P(new j -> reference i) = vote share; rows without votes are 0. Unpacks as
        (new_ids, reference_ids, P)."""
        new_ids = np.array(self.new_ids, dtype=np.int64)
        counts = np.array([self._counts[i] for i in new_ids.tolist()], dtype=np.float64)
        counts = counts.reshape(len(new_ids), len(self._reference_ids))
        totals = counts.sum(axis=1, keepdims=True)
        shares = np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)
        return ScoreMatrix(new_ids, self._reference_ids.copy(), shares)

    def assign(
        self,
        other: ScoreMatrix | None = None,
        weight: float = 1.0,
        min_score: float | Mapping[int, float] | None = None,
        excluded: Collection[tuple[int, int]] = (),
        shares: ScoreMatrix | None = None,
    ) -> Assignment:
        """Hungarian assignment maximising the sum of A = A_BYE + weight * other.

        Rows are the new ids with votes plus those of `other` (so other alone gives its own baseline);
        the matrix may be rectangular: the surplus side stays unmatched. min_score is each row's "new object"
        option: a new instance stays unmatched rather than take a pair scoring below it (chosen optimally, not
        by dropping pairs afterwards); one number for every row, or {new id: score} (rows not in it have no
        such option; float("inf"): the row never matches); None (default) matches as many pairs as possible,
        as in the paper. excluded: (new id, reference id) pairs that may not match; such a row takes another
        pair with a positive score or, without a min score of its own, the "new object" option. shares: A_BYE
        to use instead of the vote shares (`probabilities()`; open_world.fit_weighted_shares), same ids."""
        if not np.isfinite(weight) or weight < 0:
            raise ValueError(f"weight must be finite and >= 0, got {weight}")
        if isinstance(min_score, int | float) and not np.isfinite(min_score):
            raise ValueError(f"min_score must be finite, got {min_score}")
        bye = self.probabilities() if shares is None else shares
        if other is not None:
            foreign = np.setdiff1d(other.reference_ids, self._reference_ids)
            if foreign.size:
                raise ValueError(f"score matrix has reference ids unknown to the association: {foreign.tolist()}")
            new_ids = np.union1d(bye.new_ids, other.new_ids).astype(np.int64)
        else:
            new_ids = bye.new_ids
        combined = bye.aligned(new_ids, self._reference_ids)
        if other is not None:
            combined += weight * other.aligned(new_ids, self._reference_ids)
        n_new, n_ref = combined.shape
        objective = combined.copy()
        bound = float(np.abs(combined).sum()) + 1.0  # more than all real pairs together
        if excluded:
            row_of = {int(n): row for row, n in enumerate(new_ids)}
            col_of = {int(r): col for col, r in enumerate(self._reference_ids)}
            pairs = [(row_of[n], col_of[r]) for n, r in excluded if n in row_of and r in col_of]
            for row, col in pairs:
                objective[row, col] = -3.0 * bound  # worse than any option, "no option" included
            options = ({} if min_score is None else dict.fromkeys(new_ids.tolist(), float(min_score))
                       if isinstance(min_score, int | float) else dict(min_score))
            min_score = {**{int(new_ids[row]): SUPPORTED for row, _ in pairs}, **options}
        if min_score is None:
            rows, cols = linear_sum_assignment(objective, maximize=True)
        else:
            # One "stay unmatched" column per row, worth just under its min score (a tie goes to the real pair);
            # "never matches" is worth more than all real pairs together, "no such option" less than none.
            if isinstance(min_score, Mapping):
                stay = np.full((n_new, n_new), -bound)
                for row, new_id in enumerate(new_ids.tolist()):
                    if new_id in min_score:
                        stay[row, row] = min(np.nextafter(float(min_score[new_id]), -np.inf), bound)
            else:
                stay = np.full((n_new, n_new), np.nextafter(float(min_score), -np.inf))
            rows, cols = linear_sum_assignment(np.hstack([objective, stay]), maximize=True)
            real = cols < n_ref
            rows, cols = rows[real], cols[real]
        matches = {int(new_ids[r]): int(self._reference_ids[c]) for r, c in zip(rows, cols, strict=True)}
        matched_refs = set(matches.values())
        return Assignment(
            new_ids=tuple(new_ids.tolist()),
            reference_ids=self.reference_ids,
            scores=combined,
            matches=matches,
            unmatched_new_ids=tuple(i for i in new_ids.tolist() if i not in matches),
            unmatched_reference_ids=tuple(i for i in self.reference_ids if i not in matched_refs),
        )
