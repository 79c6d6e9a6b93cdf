"""Success rates of an assignment against a simulated scene's gt.json: overall, per category and per tag."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from byenc_ros.association import Assignment

GT_FORMAT = "byenc-gt/1"


def load_gt(path: Path) -> dict:
    """Read gt.json; ValueError when it is not the byenc-gt format."""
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
