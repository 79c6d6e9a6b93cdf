"""Offline association of a new trial against a scene model, and success rates against gt.json.

The per-frame loop here is what the live nodes do message by message: integrate the frame into
the new map, embed its observations as one batch, vote with the k nearest bank entries.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from byenc_ros.association import Assignment, AssociationState, ScoreMatrix
from byenc_ros.frames import Frame
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.scene_model import SceneModel
from byenc_ros.scores import make_score_provider

GT_FORMAT = "byenc-gt/1"
METHODS = ("bye", "bye-majority", "bye+appearance", "appearance", "bye+clip", "clip")
DEFAULT_METHOD = "bye+appearance"
MIN_CLOUD_POINTS = 20


@dataclass
class TrialAssociation:
    """Vote tallies of a new trial and its instance map."""

    state: AssociationState
    instance_map: InstanceMap
    last_stamp_ns: int = 0


def associate_trial(
    model: SceneModel, frames: Iterable[Frame], k: int = 10, map_config: MapConfig = MapConfig()
) -> TrialAssociation:
    """Vote every observation of the new trial, frame by frame."""
    result = TrialAssociation(AssociationState(model.bank.reference_ids),
                              InstanceMap(replace(map_config, keep_observations=False)))
    for frame in frames:
        observations = result.instance_map.integrate(frame)
        neighbour_ids, _ = model.neighbours([o.points for o in observations], k)
        for observation, ids in zip(observations, neighbour_ids, strict=True):
            result.state.add_votes(observation.instance_id, ids)
        result.last_stamp_ns = frame.stamp_ns
    return result


def usable_clouds(clouds: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Clouds with enough points for a score provider."""
    return {i: c for i, c in clouds.items() if len(c) >= MIN_CLOUD_POINTS}


def score_matrix(provider_name: str, new_clouds: dict[int, np.ndarray], reference_clouds: dict[int, np.ndarray],
                 **options: Any) -> ScoreMatrix:
    """A_other of the named provider ('appearance', 'clip')."""
    provider = make_score_provider(provider_name, **options)
    return provider.score_matrix(usable_clouds(new_clouds), usable_clouds(reference_clouds))


def majority_assignment(state: AssociationState) -> Assignment:
    """The paper's BYE-only rule: each new instance takes its majority reference id (may repeat)."""
    shares = state.probabilities()
    matches = {new_id: state.majority(new_id) for new_id in state.new_ids}
    matches = {n: r for n, r in matches.items() if r is not None}
    return Assignment(
        new_ids=state.new_ids, reference_ids=state.reference_ids,
        scores=shares.aligned(np.array(state.new_ids, np.int64), np.array(state.reference_ids, np.int64)),
        matches=matches, unmatched_new_ids=tuple(n for n in state.new_ids if n not in matches),
        unmatched_reference_ids=tuple(r for r in state.reference_ids if r not in set(matches.values())),
    )


def assign(
    method: str,
    trial: TrialAssociation,
    reference_clouds: dict[int, np.ndarray],
    weight: float = 1.0,
    provider_options: dict[str, Any] | None = None,
) -> Assignment:
    """Final assignment of one method: bye (Hungarian on A_BYE), bye-majority, bye+<provider>, <provider>."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    state = trial.state
    if method == "bye":
        return state.assign()
    if method == "bye-majority":
        return majority_assignment(state)
    provider = method.removeprefix("bye+")
    other = score_matrix(provider, trial.instance_map.instance_clouds(), reference_clouds,
                         **(provider_options or {}))
    if method.startswith("bye+"):
        return state.assign(other, weight=weight)
    return AssociationState(state.reference_ids).assign(other)


def associations_payload(trial: TrialAssociation, method: str, assignment: Assignment, final: bool = True) -> dict:
    """The associations payload (msg_schemas/associations.schema.json) of an assignment."""
    sec, nanosec = divmod(trial.last_stamp_ns, 1_000_000_000)
    return trial.state.to_payload(sec, nanosec, final=final, method=method, assignment=assignment)


def load_gt(path: Path) -> dict:
    gt = json.loads(Path(path).read_text())
    if gt.get("format") != GT_FORMAT:
        raise ValueError(f"{path}: format {gt.get('format')!r}, expected {GT_FORMAT!r}")
    return gt


@dataclass
class SuccessReport:
    """Correct / total of one method, overall, per category and per hard-case tag."""

    method: str
    correct: int = 0
    total: int = 0
    by_category: dict[str, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    by_tag: dict[str, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))

    @property
    def rate(self) -> float:
        return self.correct / self.total if self.total else 0.0

    def add(self, other: SuccessReport) -> None:
        self.correct += other.correct
        self.total += other.total
        for mine, theirs in ((self.by_category, other.by_category), (self.by_tag, other.by_tag)):
            for key, (c, t) in theirs.items():
                mine[key][0] += c
                mine[key][1] += t


def success(gt: dict, assignment: Assignment, method: str) -> SuccessReport:
    """A gt object succeeds when its new id is assigned its gt reference id (unseen/unassigned = failure)."""
    report = SuccessReport(method)
    for item in gt["objects"]:
        ok = int(assignment.reference_of(item["new_id"]) == item["reference_id"])
        report.correct += ok
        report.total += 1
        report.by_category[item["category"]][0] += ok
        report.by_category[item["category"]][1] += 1
        for tag in item.get("tags", []):
            report.by_tag[tag][0] += ok
            report.by_tag[tag][1] += 1
    return report


def success_table(reports: list[SuccessReport]) -> str:
    """Methods as columns; overall, per-tag and per-category rows as 'rate% (correct/total)'."""
    def cell(pair: list[int] | None) -> str:
        return "-" if not pair or not pair[1] else f"{100.0 * pair[0] / pair[1]:5.1f}% ({pair[0]}/{pair[1]})"

    width = max(16, *(len(r.method) + 2 for r in reports))
    header = f"{'':<22}" + "".join(f"{r.method:>{width}}" for r in reports)
    lines = [header, f"{'overall':<22}" + "".join(f"{cell([r.correct, r.total]):>{width}}" for r in reports)]
    for title, attribute in (("tag", "by_tag"), ("category", "by_category")):
        keys = sorted({key for r in reports for key in getattr(r, attribute)})
        for key in keys:
            lines.append(f"{title + ' ' + key:<22}"
                         + "".join(f"{cell(getattr(r, attribute).get(key)):>{width}}" for r in reports))
    return "\n".join(lines)


def draw_success_chart(reports: list[SuccessReport], path: Path, title: str) -> None:
    """Bar chart of success rates: overall and per hard-case tag, one bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = ["overall", *sorted({tag for r in reports for tag in r.by_tag})]
    figure, axes = plt.subplots(figsize=(max(6, 1.6 * len(groups) * len(reports) / 3), 4))
    width = 0.8 / max(1, len(reports))
    for n, report in enumerate(reports):
        rates = [report.rate] + [
            report.by_tag[g][0] / report.by_tag[g][1] if report.by_tag.get(g) and report.by_tag[g][1] else 0.0
            for g in groups[1:]
        ]
        positions = np.arange(len(groups)) + (n - (len(reports) - 1) / 2) * width
        bars = axes.bar(positions, [100 * r for r in rates], width, label=report.method)
        axes.bar_label(bars, fmt="%.0f", fontsize=7)
    axes.set_xticks(np.arange(len(groups)), groups)
    axes.set_ylabel("success rate [%]")
    axes.set_ylim(0, 105)
    axes.set_title(title)
    axes.legend(fontsize=8, loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
