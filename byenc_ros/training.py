"""Per-scene contrastive training of the point cloud encoder (paper Sec. IV-C, SimCLR scheme).

Each iteration draws `batch_size` anchors plus one positive each (another observation of the same
id when the id has one, else the same observation, augmented independently) and minimises NT-Xent on
the projection-head outputs. Observations are preprocessed once; augmentation runs on the cached
batches. The checkpoint with the lowest validation loss is kept.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from matplotlib.figure import Figure
from torch import nn
from tqdm import tqdm

from byenc_ros.allocator import reuse_freed_memory
from byenc_ros.checkpoint import CHECKPOINT_NAME, EncoderCheckpoint, resolve_device
from byenc_ros.encoders import ProjectionHead, build_encoder
from byenc_ros.preprocess import augment, preprocess_batch

LOG_NAME = "train_log.csv"
PLOT_NAME = "loss_curve.png"


@dataclass
class TrainConfig:
    """Training settings; the defaults are the fast CPU schedule (config/train_default.yaml).

    encoder: keyword arguments of the backbone constructor (layer sizes; empty = the paper's).
    subsample_factor: clouds above subsample_factor x num_points points are evenly thinned to that many
    before the voxel grid and farthest point sampling (`preprocess_points`; 0 = the paper's sampling).
    epochs / max_iterations: training stops at whichever comes first (None = no iteration cap).
    val_every: iterations between validations; patience: validations without improvement before
    stopping early (None = never). bn_calibration_batches: training batches that re-estimate the
    BatchNorm statistics before each validation / checkpoint (0 = keep the momentum averages).
    num_threads: torch CPU threads during training (None = `free_cpus()` when training starts: on two cores
    beside one CPU-bound process one thread trained in 151 s and two in 187 s; idle, two threads are faster).
    """

    arch: str = "pointnet"
    encoder: dict[str, Any] = field(default_factory=dict)
    num_points: int = 256
    voxel_size: float = 0.01
    subsample_factor: int = 2
    batch_size: int = 64
    lr: float = 0.003
    temperature: float = 0.1
    epochs: float = 300.0
    max_iterations: int | None = 400
    val_fraction: float = 0.1
    val_every: int = 50
    patience: int | None = None
    bn_calibration_batches: int = 4
    jitter_max: float = 0.03
    rot_max_deg: float = 30.0
    brightness_max: float = 0.4
    channel_gain_max: float = 0.2
    l2_normalize_embeddings: bool = True
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    progress: bool = True

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TrainConfig:
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown training config keys {unknown}")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        with open(path, encoding="utf-8") as stream:
            values = yaml.safe_load(stream) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a training config must be a YAML mapping")
        try:
            return cls.from_dict(values)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: {error}") from error

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class TrainResult:
    """Where the outputs went and how training went (best_* describe the kept checkpoint)."""

    checkpoint_path: Path
    log_csv_path: Path
    loss_png_path: Path
    best_iteration: int
    best_val_loss: float
    iterations: int
    num_train: int
    num_val: int
    preprocess_s: float
    elapsed_s: float
    device: str
    threads: int


def free_cpus(window_s: float = 0.25) -> int:
    """CPUs of this process's affinity that other processes on the machine leave idle: the machine's busy CPU
    time over window_s (/proc/stat: user, nice, system, irq, softirq) less this process's own, rounded to whole
    CPUs, at least 1."""
    cpus = len(os.sched_getaffinity(0))

    def busy_s() -> float:
        user, nice, system, _, _, irq, softirq = (int(v) for v in Path("/proc/stat").read_text().split()[1:8])
        return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")

    def own_s() -> float:
        times = os.times()
        return times.user + times.system

    busy, own, started = busy_s(), own_s(), time.monotonic()
    time.sleep(window_s)
    others = (busy_s() - busy - (own_s() - own)) / (time.monotonic() - started)
    return min(cpus, max(1, math.floor(cpus - others + 0.5)))


def nt_xent_loss(
    anchors: torch.Tensor, positives: torch.Tensor, labels: torch.Tensor, temperature: float
) -> torch.Tensor:
    """NT-Xent over 2B projections: anchors[i] and positives[i] form a pair with id labels[i].

    Every one of the 2B rows is an anchor; its denominator holds its partner and every row of another
    id (rows of the same id other than the partner are neither positives nor negatives).
    """
    projections = nn.functional.normalize(torch.cat([anchors, positives]), dim=1)
    ids = torch.cat([labels, labels])
    count, pairs = len(projections), len(anchors)
    similarity = projections @ projections.T / temperature
    rows = torch.arange(count, device=projections.device)
    partners = (rows + pairs) % count
    in_denominator = ids.unsqueeze(0) != ids.unsqueeze(1)
    in_denominator[rows, partners] = True
    log_denominator = torch.logsumexp(similarity.masked_fill(~in_denominator, float("-inf")), dim=1)
    return (log_denominator - similarity[rows, partners]).mean()


def split_train_val(labels: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split stratified by id: round(val_fraction * n) of each id's n observations go to validation,
    always leaving one for training -> (train indices, validation indices), each sorted."""
    rng = np.random.default_rng(seed)
    val: list[np.ndarray] = []
    for label in np.unique(labels):
        members = rng.permutation(np.flatnonzero(labels == label))
        val.append(members[: min(int(round(val_fraction * len(members))), len(members) - 1)])
    val_idx = np.sort(np.concatenate(val)).astype(np.int64)
    train_idx = np.setdiff1d(np.arange(len(labels)), val_idx)
    return train_idx, val_idx


class PairSampler:
    """Anchors in shuffled epochs over `indices`, each with a positive of the same label among them."""

    def __init__(self, indices: np.ndarray, labels: np.ndarray, rng: np.random.Generator) -> None:
        self.indices = np.asarray(indices, dtype=np.int64)
        self.rng = rng
        self.members = {
            int(y): self.indices[labels[self.indices] == y] for y in np.unique(labels[self.indices])
        }
        self.labels = labels

    def positives(self, anchors: np.ndarray) -> np.ndarray:
        """For each anchor, a random other observation of its id, or itself when its id has only one."""
        chosen = anchors.copy()
        for n, anchor in enumerate(anchors):
            group = self.members[int(self.labels[anchor])]
            if len(group) > 1:
                pick = int(self.rng.integers(0, len(group) - 1))
                chosen[n] = group[pick] if group[pick] != anchor else group[-1]
        return chosen

    def epoch(self, batch_size: int, drop_last: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """One shuffled pass -> [(anchors, positives)]; drop_last drops a final partial batch."""
        order = self.rng.permutation(self.indices)
        stop = len(order) - len(order) % batch_size if drop_last and len(order) >= batch_size else len(order)
        return [
            (order[i : i + batch_size], self.positives(order[i : i + batch_size]))
            for i in range(0, stop, batch_size)
        ]


def augment_like(clouds: torch.Tensor, rng: torch.Generator, config: TrainConfig) -> torch.Tensor:
    """`augment` with the config's ranges."""
    return augment(
        clouds, rng, config.jitter_max, config.rot_max_deg, config.brightness_max, config.channel_gain_max
    )


def batch_loss(
    encoder: nn.Module,
    head: nn.Module,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    pair: tuple[np.ndarray, np.ndarray],
    config: TrainConfig,
    rng: torch.Generator,
) -> torch.Tensor:
    """NT-Xent of one (anchors, positives) batch of cached inputs after augmentation."""
    anchors, positives = (torch.from_numpy(i).to(inputs.device) for i in pair)
    clouds = augment_like(inputs[torch.cat([anchors, positives])], rng, config)
    projections = head(encoder(clouds))
    return nt_xent_loss(
        projections[: len(anchors)], projections[len(anchors) :], labels[anchors], config.temperature
    )


def recalibrate_batchnorm(
    encoder: nn.Module,
    inputs: torch.Tensor,
    batches: Sequence[tuple[np.ndarray, np.ndarray]],
    config: TrainConfig,
) -> None:
    """Precise BatchNorm: re-estimate the running statistics of the current weights as plain averages
    over fixed augmented training batches. The momentum averages lag the weights (they sit at their
    initial values for the first ~30 iterations, which collapses eval-mode embeddings), and eval mode is
    what validation, the memory bank and inference use. No batches: nothing changes."""
    if not batches:
        return
    norms = [m for m in encoder.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None
    was_training = encoder.training
    encoder.train()
    rng = torch.Generator(device=inputs.device).manual_seed(config.seed + 3)
    with torch.no_grad():
        for anchors, positives in batches:
            chosen = torch.from_numpy(np.concatenate([anchors, positives])).to(inputs.device)
            encoder(augment_like(inputs[chosen], rng, config))
    for norm, momentum in zip(norms, momenta, strict=True):
        norm.momentum = momentum
    encoder.train(was_training)


def validation_loss(
    encoder: nn.Module,
    head: nn.Module,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    batches: Sequence[tuple[np.ndarray, np.ndarray]],
    config: TrainConfig,
) -> float:
    """Mean NT-Xent over fixed validation batches with a fixed augmentation seed (eval mode), so values
    from different iterations are comparable."""
    was_training = encoder.training
    encoder.eval()
    head.eval()
    rng = torch.Generator(device=inputs.device).manual_seed(config.seed + 2)
    with torch.inference_mode():
        losses = [batch_loss(encoder, head, inputs, labels, pair, config, rng).item() for pair in batches]
    encoder.train(was_training)
    head.train(was_training)
    return float(np.mean(losses))


def validation_batches(
    labels: np.ndarray, val_idx: np.ndarray, config: TrainConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The fixed validation pairs (positives drawn within the validation set)."""
    sampler = PairSampler(val_idx, labels, np.random.default_rng(config.seed + 1))
    return sampler.epoch(config.batch_size, drop_last=False)


def calibration_batches(
    labels: np.ndarray, train_idx: np.ndarray, config: TrainConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The fixed training pairs used by `recalibrate_batchnorm`."""
    sampler = PairSampler(train_idx, labels, np.random.default_rng(config.seed + 4))
    return sampler.epoch(min(config.batch_size, len(train_idx)), drop_last=True)[
        : config.bn_calibration_batches
    ]


def train_encoder(
    points_list: Sequence[np.ndarray], labels: np.ndarray, config: TrainConfig, out_dir: str | Path
) -> TrainResult:
    """Train an encoder on one scene's observations; writes encoder.pt (best validation loss),
    train_log.csv (iteration, train_loss, val_loss, elapsed_s) and loss_curve.png to out_dir.
    Switches the process to `reuse_freed_memory`."""
    start = time.perf_counter()
    reuse_freed_memory()
    labels = np.asarray(labels, dtype=np.int64)
    if len(points_list) != len(labels):
        raise ValueError(f"{len(points_list)} point clouds but {len(labels)} labels")
    if len(np.unique(labels)) < 2:
        raise ValueError("contrastive training needs observations of at least two ids")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads or free_cpus())
    try:
        return _train(points_list, labels, config, out_dir, start)
    finally:
        torch.set_num_threads(threads)


def _train(
    points_list: Sequence[np.ndarray], labels: np.ndarray, config: TrainConfig, out_dir: Path, start: float
) -> TrainResult:
    torch.manual_seed(config.seed)
    device = resolve_device(config.device)

    train_idx, val_idx = split_train_val(labels, config.val_fraction, config.seed)
    if len(val_idx) == 0:
        raise ValueError(f"val_fraction {config.val_fraction} leaves no validation observations")
    inputs = preprocess_batch(points_list, config.num_points, config.voxel_size, config.subsample_factor)
    inputs = torch.from_numpy(inputs).to(device)
    preprocess_s = time.perf_counter() - start
    labels_t = torch.from_numpy(labels).to(device)

    encoder = build_encoder(config.arch, **config.encoder).to(device)
    head = ProjectionHead(in_dim=encoder.embed_dim).to(device)
    optimizer = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=config.lr)
    sampler = PairSampler(train_idx, labels, np.random.default_rng(config.seed))
    val_pairs = validation_batches(labels, val_idx, config)
    calibration_pairs = calibration_batches(labels, train_idx, config)
    batch_size = min(config.batch_size, len(train_idx))
    per_epoch = max(1, len(train_idx) // batch_size)
    total = math.ceil(config.epochs * per_epoch)
    if config.max_iterations is not None:
        total = min(total, config.max_iterations)
    augment_rng = torch.Generator(device=device).manual_seed(config.seed)

    rows: list[tuple[int, float, float, float]] = []
    best_loss, best_iteration, stale, recent = math.inf, 0, 0, []
    checkpoint_path = out_dir / CHECKPOINT_NAME
    iteration = 0
    progress = tqdm(total=total, desc=f"train {config.arch}", unit="it", disable=not config.progress)
    encoder.train()
    head.train()
    while iteration < total:
        for pair in sampler.epoch(batch_size, drop_last=True):
            loss = batch_loss(encoder, head, inputs, labels_t, pair, config, augment_rng)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            iteration += 1
            recent.append(loss.item())
            progress.update()
            if iteration % config.val_every == 0 or iteration == total:
                recalibrate_batchnorm(encoder, inputs, calibration_pairs, config)
                val_loss = validation_loss(encoder, head, inputs, labels_t, val_pairs, config)
                rows.append((iteration, float(np.mean(recent)), val_loss, time.perf_counter() - start))
                recent = []
                progress.set_postfix(
                    train=f"{rows[-1][1]:.3f}", val=f"{val_loss:.3f}", best=f"{min(best_loss, val_loss):.3f}"
                )
                if val_loss < best_loss:
                    best_loss, best_iteration, stale = val_loss, iteration, 0
                    EncoderCheckpoint.from_modules(
                        config.arch,
                        config.encoder,
                        encoder,
                        head,
                        num_points=config.num_points,
                        voxel_size=config.voxel_size,
                        subsample_factor=config.subsample_factor,
                        l2_normalize=config.l2_normalize_embeddings,
                        iteration=iteration,
                        val_loss=val_loss,
                        train_config=config.to_dict(),
                    ).save(checkpoint_path)
                else:
                    stale += 1
                if config.patience is not None and stale >= config.patience:
                    total = iteration
            if iteration >= total:
                break
    progress.close()

    log_path, plot_path = out_dir / LOG_NAME, out_dir / PLOT_NAME
    write_log(log_path, rows)
    plot_losses(plot_path, rows, best_iteration)
    return TrainResult(
        checkpoint_path=checkpoint_path,
        log_csv_path=log_path,
        loss_png_path=plot_path,
        best_iteration=best_iteration,
        best_val_loss=best_loss,
        iterations=iteration,
        num_train=len(train_idx),
        num_val=len(val_idx),
        preprocess_s=preprocess_s,
        elapsed_s=time.perf_counter() - start,
        device=str(device),
        threads=torch.get_num_threads(),
    )


def write_log(path: Path, rows: Sequence[tuple[int, float, float, float]]) -> None:
    """CSV with one row per validation: iteration, mean train loss since the previous row, val loss, time."""
    with open(path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(["iteration", "train_loss", "val_loss", "elapsed_s"])
        writer.writerows((it, f"{tr:.6f}", f"{va:.6f}", f"{t:.2f}") for it, tr, va, t in rows)


def plot_losses(path: Path, rows: Sequence[tuple[int, float, float, float]], best_iteration: int) -> None:
    """Train / validation loss against iteration, the kept checkpoint marked."""
    figure = Figure(figsize=(6, 4), dpi=100)
    axes = figure.add_subplot()
    iterations = [r[0] for r in rows]
    axes.plot(iterations, [r[1] for r in rows], marker=".", label="train (mean since last validation)")
    axes.plot(iterations, [r[2] for r in rows], marker=".", label="validation")
    axes.axvline(best_iteration, color="grey", linestyle="--", label=f"kept checkpoint (it {best_iteration})")
    axes.set_xlabel("iteration")
    axes.set_ylabel("NT-Xent loss")
    axes.legend()
    figure.tight_layout()
    figure.savefig(path)
