"""Success rates of an assignment against a simulated scene's gt.json: overall, per category and per tag."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from byenc_ros.association import Assignment
from byenc_ros.mapping import (
    INSTANCES_NAME,
    MAP_DIR,
    MASK_LABELS_NAME,
    InstanceMap,
    MapConfig,
    load_instance_clouds,
    load_mask_labels,
)
from byenc_ros.open_world import ChangeReport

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
    rows = [(f"{title} {key}", attribute, key) for title, attribute in (("tag", "by_tag"), ("category", "by_category"))
            for key in sorted({key for r in reports for key in getattr(r, attribute)})]
    label = max([22, *(len(name) + 1 for name, _, _ in rows)])
    header = f"{'':<{label}}" + "".join(f"{r.method:>{width}}" for r in reports)
    lines = [header, f"{'overall':<{label}}" + "".join(f"{cell([r.correct, r.total]):>{width}}" for r in reports)]
    for name, attribute, key in rows:
        lines.append(f"{name:<{label}}" + "".join(f"{cell(getattr(r, attribute).get(key)):>{width}}" for r in reports))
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


@dataclass
class Detection:
    """True / false positives and false negatives of one yes-no decision (added, removed)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, predicted: set[int], actual: set[int]) -> None:
        self.tp += len(predicted & actual)
        self.fp += len(predicted - actual)
        self.fn += len(actual - predicted)

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0


@dataclass
class OpenWorldReport:
    """Open-world quality of one method: added / removed detection, moved vs unchanged, relocalisation.

    added: new instances seen only in the new trial (added, or hidden from the reference trajectory) are the
    positives, predicted = no reference id; removed: reference objects taken away (not those that are still
    there but unseen) are the positives, predicted = removed_reference_ids; unseen: reference objects still
    there that the new trajectory never showed (gt `hidden_in_new`) are the positives, predicted =
    unseen_reference_ids. moved: over the objects matched to
    their true reference object. Relocalisation as in Living Scenes, over the correctly matched moved objects:
    RTE = distance between the predicted and the true motion of the reference centroid, RRE = angle of
    R_pred^T R_true, taken up to the object's own symmetry (the smallest over gt's `symmetry_yaws_deg`, the yaws
    that map its mesh onto itself: a cube turned by 90 degrees is the same cube); rre_raw_deg without that."""

    method: str
    added: Detection = field(default_factory=Detection)
    removed: Detection = field(default_factory=Detection)
    unseen: Detection = field(default_factory=Detection)
    moved_correct: int = 0
    moved_total: int = 0
    displacement_errors_m: list[float] = field(default_factory=list)
    rte_m: list[float] = field(default_factory=list)
    rre_deg: list[float] = field(default_factory=list)
    rre_raw_deg: list[float] = field(default_factory=list)
    motion_of_unmoved_m: list[float] = field(default_factory=list)  # registered motion of the centroid [m]
    motion_of_moved_m: list[float] = field(default_factory=list)

    def merge(self, other: OpenWorldReport) -> None:
        for mine, theirs in ((self.added, other.added), (self.removed, other.removed), (self.unseen, other.unseen)):
            mine.tp, mine.fp, mine.fn = mine.tp + theirs.tp, mine.fp + theirs.fp, mine.fn + theirs.fn
        self.moved_correct += other.moved_correct
        self.moved_total += other.moved_total
        self.displacement_errors_m += other.displacement_errors_m
        self.rte_m += other.rte_m
        self.rre_deg += other.rre_deg
        self.rre_raw_deg += other.rre_raw_deg
        self.motion_of_unmoved_m += other.motion_of_unmoved_m
        self.motion_of_moved_m += other.motion_of_moved_m

    @property
    def relocalised(self) -> float:
        """Recall at (10 cm, 10 deg) over the correctly matched moved objects."""
        hits = sum(t <= 0.10 and r <= 10.0 for t, r in zip(self.rte_m, self.rre_deg, strict=True))
        return hits / len(self.rte_m) if self.rte_m else 0.0


def true_motion(item: dict) -> np.ndarray:
    """(4, 4) gt motion of a gt object (upright: yaw about world z, then translation)."""
    yaw = np.radians(item["motion"]["yaw_deg"])
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = item["motion"]["translation"]
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def yaw_matrix(yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def open_world_scores(gt: dict, assignment: Assignment, changes: ChangeReport, method: str) -> OpenWorldReport:
    """Score an assignment's open-world report against gt.json (see OpenWorldReport)."""
    report = OpenWorldReport(method)
    seen_new = {o["new_id"] for o in gt["objects"]} | set(gt["added"]) | set(gt["hidden_in_reference"])
    predicted_added = {n for n in seen_new if n in changes.objects and changes.objects[n].reference_id is None}
    report.added.add(predicted_added, set(gt["added"]) | set(gt["hidden_in_reference"]))
    report.removed.add(set(changes.removed_reference_ids), set(gt["removed"]))
    report.unseen.add(set(changes.unseen_reference_ids), set(gt["hidden_in_new"]))
    for item in gt["objects"]:
        change = changes.objects.get(item["new_id"])
        if change is None or assignment.reference_of(item["new_id"]) != item["reference_id"]:
            continue
        if change.status in ("moved", "unchanged"):
            report.moved_total += 1
            report.moved_correct += int(change.moved == item["moved"])
        if change.motion is not None and change.reference_position is not None:
            distance = change.motion.moved_distance(change.reference_position)
            (report.motion_of_moved_m if item["moved"] else report.motion_of_unmoved_m).append(distance)
        true_displacement = float(np.linalg.norm(np.subtract(item["new_position"], item["reference_position"])))
        if change.displacement_m is not None:
            report.displacement_errors_m.append(abs(change.displacement_m - true_displacement))
        if item["moved"] and change.motion is not None and change.reference_position is not None:
            truth, centre = true_motion(item), change.reference_position
            predicted = change.motion.transform
            report.rte_m.append(float(np.linalg.norm(predicted[:3, :3] @ centre + predicted[:3, 3]
                                                     - truth[:3, :3] @ centre - truth[:3, 3])))
            error = predicted[:3, :3].T @ truth[:3, :3]
            report.rre_raw_deg.append(rotation_angle_deg(error))
            report.rre_deg.append(min(rotation_angle_deg(error @ yaw_matrix(yaw)) for yaw in item["symmetry_yaws_deg"]))
    return report


def motion_range(report: OpenWorldReport) -> str:
    """Largest registered motion of an unmoved object / smallest of a moved one [cm]: where the moved threshold
    can lie."""
    unmoved = f"{100 * max(report.motion_of_unmoved_m):.1f}" if report.motion_of_unmoved_m else "-"
    moved = f"{100 * min(report.motion_of_moved_m):.1f}" if report.motion_of_moved_m else "-"
    return f"{unmoved}/{moved}"


def open_world_table(reports: list[OpenWorldReport]) -> str:
    """Methods as rows: added, removed and unseen P / R / F1, moved accuracy, median errors, relocalisation
    recall."""
    def median(values: list[float], scale: float = 1.0) -> str:
        return f"{scale * float(np.median(values)):.1f}" if values else "-"

    width = max(16, *(len(r.method) + 2 for r in reports))
    lines = [f"{'':<{width}} {'added P/R/F1':>18} {'removed P/R/F1':>18} {'unseen P/R/F1':>18} {'moved acc':>12} "
             f"{'disp err cm':>12} "
             f"{'RTE cm':>7} {'RRE deg':>8} {'raw':>6} {'@10cm,10deg':>12} {'unmoved max/moved min cm':>25}"]
    for r in reports:
        def prf(d: Detection) -> str:
            return f"{d.precision:.2f}/{d.recall:.2f}/{d.f1:.2f}"
        moved = f"{r.moved_correct}/{r.moved_total}" if r.moved_total else "-"
        lines.append(f"{r.method:<{width}} {prf(r.added):>18} {prf(r.removed):>18} {prf(r.unseen):>18} {moved:>12} "
                     f"{median(r.displacement_errors_m, 100):>12} {median(r.rte_m, 100):>7} {median(r.rre_deg):>8} "
                     f"{median(r.rre_raw_deg):>6} "
                     f"{(f'{r.relocalised:.2f} ({len(r.rte_m)})' if r.rte_m else '-'):>12} "
                     f"{motion_range(r):>25}")
    return "\n".join(lines)


def draw_changes_map(reference_clouds: dict[int, np.ndarray], new_clouds: dict[int, np.ndarray],
                     changes: ChangeReport, path: Path, title: str) -> None:
    """Top-down picture of both trials: reference objects in light grey, new objects coloured by status
    (unchanged grey, moved orange with an arrow from the old place, added blue), removed reference objects
    crossed out in red, unseen ones marked '?'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"unchanged": "0.45", "moved": "tab:orange", "added": "tab:blue", "unknown": "tab:purple"}
    figure, axes = plt.subplots(figsize=(8, 8))
    for cloud in reference_clouds.values():
        axes.scatter(cloud[::4, 0], cloud[::4, 1], s=1, c="0.85", linewidths=0)
    for new_id, change in changes.objects.items():
        cloud = new_clouds.get(new_id)
        if cloud is None:
            continue
        axes.scatter(cloud[::4, 0], cloud[::4, 1], s=2, c=colours[change.status], linewidths=0)
        x, y = cloud[:, 0].mean(), cloud[:, 1].mean()
        axes.annotate(f"{new_id}->{change.reference_id if change.reference_id is not None else 'new'}", (x, y),
                      fontsize=6, ha="center", va="bottom")
        if change.moved and change.reference_position is not None:
            old = change.reference_position
            axes.annotate("", (x, y), (old[0], old[1]),
                          arrowprops={"arrowstyle": "->", "color": "tab:orange", "lw": 1.2})
    for reference_id in (*changes.removed_reference_ids, *changes.unseen_reference_ids):
        cloud = reference_clouds.get(reference_id)
        if cloud is None:
            continue
        x, y = cloud[:, 0].mean(), cloud[:, 1].mean()
        removed = reference_id in changes.removed_reference_ids
        axes.scatter([x], [y], marker="x" if removed else "$?$", s=120, c="tab:red" if removed else "0.3")
        axes.annotate(f"{reference_id} {'removed' if removed else 'unseen'}", (x, y), fontsize=6, ha="center",
                      va="top", color="tab:red" if removed else "0.3")
    handles = [plt.Line2D([], [], ls="", marker="o", color=c, label=s) for s, c in colours.items() if s != "unknown"]
    handles += [plt.Line2D([], [], ls="", marker="o", color="0.85", label="reference trial"),
                plt.Line2D([], [], ls="", marker="x", color="tab:red", label="removed")]
    axes.legend(handles=handles, fontsize=8, loc="upper right")
    axes.set_aspect("equal")
    axes.set_xlabel("x [m]")
    axes.set_ylabel("y [m]")
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


@dataclass(frozen=True)
class InstanceReport:
    """How a trial's fused instances (per-frame ids) came out against its objects (gt.json frame_labels): objects
    fused into exactly one instance, extra instances of an object (duplicates), instances holding a second object
    (merges: >= 20 % of their pixels) and instances no object dominates (ghosts: none >= 50 %)."""

    objects: int
    exactly_one: int
    duplicates: int
    merges: int
    ghosts: int

    def row(self, trial: str) -> str:
        share = self.exactly_one / self.objects if self.objects else 0.0
        return (f"{trial:>9}: {self.objects} objects, {self.exactly_one} ({100 * share:.1f} %) as exactly one "
                f"instance; duplicates {self.duplicates}, merges {self.merges}, ghosts {self.ghosts}")


def instance_composition(frame_labels: dict, mask_labels: list[tuple[int, int, int]],
                         kept: set[int]) -> dict[int, dict[int, int]]:
    """{instance id: {true object id: pixels}} of the kept instances, from gt's frame_labels of the trial
    ({stamp: {label: {true id: pixels}}}) and the map's (stamp, label, instance id) rows."""
    composition: dict[int, dict[int, int]] = {i: defaultdict(int) for i in kept}
    for stamp, label, instance in mask_labels:
        if instance in composition:
            for true_id, pixels in frame_labels.get(str(stamp), {}).get(str(label), {}).items():
                composition[instance][int(true_id)] += int(pixels)
    return composition


def seen_objects(frame_labels: dict, config: MapConfig) -> set[int]:
    """True ids of the objects a map can hold: in at least tracking.min_observations frames with a mask of at
    least min_points pixels (gt frame_labels of a trial)."""
    frames: dict[int, int] = defaultdict(int)
    for labels in frame_labels.values():
        for true_id in {int(t) for parts in labels.values() for t, pixels in parts.items()
                        if pixels >= config.min_points}:
            frames[true_id] += 1
    return {t for t, n in frames.items() if n >= config.tracking.min_observations}


def instance_report(composition: dict[int, dict[int, int]], objects: set[int]) -> InstanceReport:
    """Score a trial's instance composition (instance_composition) over its objects' true ids."""
    main: dict[int, list[int]] = defaultdict(list)
    merges = ghosts = 0
    for instance, parts in composition.items():
        total = sum(parts.values())
        ranked = sorted(parts.values(), reverse=True)
        if not total or ranked[0] < 0.5 * total:
            ghosts += 1
            continue
        if len(ranked) > 1 and ranked[1] >= 0.2 * total:
            merges += 1
        main[max(parts, key=parts.get)].append(instance)
    exactly_one = sum(1 for o in objects if len(main.get(o, [])) == 1)
    duplicates = sum(max(0, len(instances) - 1) for instances in main.values())
    return InstanceReport(len(objects), exactly_one, duplicates, merges, ghosts)


def tracked_gt(gt: dict, reference: dict[int, dict[int, int]], new: dict[int, dict[int, int]]) -> dict:
    """gt.json in the instance ids of per-frame maps: each object's id becomes the instance holding most of its
    pixels in that trial (compositions from instance_composition); an object no instance holds gets id 0 (its
    match then fails)."""
    def main_instances(composition: dict[int, dict[int, int]]) -> dict[int, int]:
        best: dict[int, tuple[int, int]] = {}
        for instance, parts in composition.items():
            for true_id, pixels in parts.items():
                if pixels > best.get(true_id, (0, 0))[0]:
                    best[true_id] = (pixels, instance)
        return {true_id: instance for true_id, (_, instance) in best.items()}

    in_reference, in_new = main_instances(reference), main_instances(new)
    translated = {**gt, "objects": [{**item, "reference_id": in_reference.get(item["reference_id"], 0),
                                     "new_id": in_new.get(item["new_id"], 0)} for item in gt["objects"]]}
    for key, ids in (("added", in_new), ("hidden_in_reference", in_new), ("removed", in_reference),
                     ("hidden_in_new", in_reference), ("covered_in_reference", in_new),
                     ("covered_in_new", in_reference)):
        translated[key] = sorted({ids[i] for i in gt.get(key, ()) if i in ids})
    return translated


def per_frame_gt(gt: dict, model_dir: Path, new_map: InstanceMap) -> tuple[dict, dict[str, InstanceReport]]:
    """gt.json in the instance ids of per-frame maps (the model's reference map and the new trial's), and how
    each trial's objects came out as instances; ValueError without gt frame_labels."""
    if "frame_labels" not in gt:
        raise ValueError("--instance-ids per_frame with --gt needs a gt.json with frame_labels (simulate "
                         "--per-frame-ids)")
    reference_map = Path(model_dir) / MAP_DIR
    reference = instance_composition(gt["frame_labels"]["reference"], load_mask_labels(
        reference_map / MASK_LABELS_NAME), set(load_instance_clouds(reference_map / INSTANCES_NAME)[0]))
    new = instance_composition(gt["frame_labels"]["new"], new_map.resolved_mask_labels(), set(new_map.instance_ids))
    reports = {trial: instance_report(composition, seen_objects(gt["frame_labels"][trial], new_map.config))
               for trial, composition in (("reference", reference), ("new", new))}
    return tracked_gt(gt, reference, new), reports
