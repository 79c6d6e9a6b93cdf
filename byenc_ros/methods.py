"""Association methods by name, one table for `evaluate` and the association node (paper Sec. IV-E).

`bye`: Hungarian on A_BYE (vote shares); `bye-majority`: the paper's majority vote per new object;
`bye+<provider>`: Hungarian on A_BYE + w A_other; `<provider>`: Hungarian on A_other alone. A provider
(`appearance`, `clip`) scores the fused instance clouds of the new trial against the reference ones.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from byenc_ros.association import Assignment, AssociationState, ScoreMatrix
from byenc_ros.scores import PROVIDERS, ScoreProvider, ScoreProviderError, make_score_provider

METHODS = ("bye", "bye-majority", *(f"bye+{name}" for name in PROVIDERS), *PROVIDERS)
DEFAULT_METHOD = "bye+appearance"
DEFAULT_WEIGHT = 0.15
"""w of bye+<provider>: A = A_BYE + w A_other. The paper's CLIP fusion is the plain sum (w = 1); with the appearance
provider, on 71 scenes (1415 objects) w = 0.15 gave 1386 right, w = 1 1379 and `bye` alone 1384, and on 15 fresh
scenes (263 objects) w = 0.15 gave what `bye` did where w = 1 lost 2 objects (README, Measured)."""
MIN_CLOUD_POINTS = 20  # instance clouds with fewer points are not scored by a provider


@dataclass(frozen=True)
class Method:
    """A parsed method name: whether it uses the BYE votes, and its score provider (if any)."""

    name: str
    votes: bool
    provider: str | None


def parse_method(name: str) -> Method:
    """'bye+appearance' -> Method(votes=True, provider='appearance'); ValueError lists the known methods."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    if name in ("bye", "bye-majority"):
        return Method(name, True, None)
    return Method(name, name.startswith("bye+"), name.removeprefix("bye+"))


def method_provider(method: Method, clip_checkpoint: str | os.PathLike[str] | None = None) -> ScoreProvider | None:
    """The score provider a method needs (None for bye, bye-majority); ScoreProviderError when it cannot be built."""
    if method.provider is None:
        return None
    if method.provider == "clip":
        if not clip_checkpoint:
            raise ScoreProviderError(f"method {method.name} needs open_clip weights on disk (clip weights option)")
        return make_score_provider("clip", checkpoint=clip_checkpoint)
    return make_score_provider(method.provider)


def usable_clouds(clouds: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Clouds with enough points for a score provider."""
    return {i: c for i, c in clouds.items() if len(c) >= MIN_CLOUD_POINTS}


def provider_scores(provider: ScoreProvider, new_clouds: dict[int, np.ndarray],
                    reference_clouds: dict[int, np.ndarray]) -> ScoreMatrix:
    """A_other: the provider's scores of the new trial's instance clouds against the reference ones."""
    return provider.score_matrix(usable_clouds(new_clouds), usable_clouds(reference_clouds))


def majority_assignment(state: AssociationState, novel: frozenset[int] = frozenset(),
                        excluded: Collection[tuple[int, int]] = ()) -> Assignment:
    """The paper's BYE-only rule: each new instance takes its majority reference id (may repeat); novel ones and
    those whose majority pair is excluded none."""
    shares, excluded = state.probabilities(), set(excluded)
    matches = {new_id: state.majority(new_id) for new_id in state.new_ids if new_id not in novel}
    matches = {n: r for n, r in matches.items() if r is not None and (n, r) not in excluded}
    return Assignment(
        new_ids=state.new_ids, reference_ids=state.reference_ids,
        scores=shares.aligned(np.array(state.new_ids, np.int64), np.array(state.reference_ids, np.int64)),
        matches=matches, unmatched_new_ids=tuple(n for n in state.new_ids if n not in matches),
        unmatched_reference_ids=tuple(r for r in state.reference_ids if r not in set(matches.values())),
    )


def method_assignment(method: Method, state: AssociationState, other: ScoreMatrix | None,
                      weight: float = DEFAULT_WEIGHT, novel: frozenset[int] = frozenset(),
                      excluded: Collection[tuple[int, int]] = (), shares: ScoreMatrix | None = None) -> Assignment:
    """The assignment of a method from the vote tallies and, for a provider method, A_other (None: not yet
    scored, the votes alone decide). New instances in `novel` (byenc_ros.open_world.novel_ids) take their
    "new object" option: no reference id; a provider alone has no votes, hence no novelty, and ignores it.
    excluded: (new id, reference id) pairs that may not match; shares: A_BYE instead of the vote shares (both as in
    AssociationState.assign; the majority rule counts votes, so shares do not change it)."""
    if method.name == "bye-majority":
        return majority_assignment(state, novel, excluded)
    if not method.votes:
        return AssociationState(state.reference_ids).assign(other, excluded=excluded)
    return state.assign(other if method.provider else None, weight=weight,
                        min_score=dict.fromkeys(novel, float("inf")) if novel else None, excluded=excluded,
                        shares=shares)
