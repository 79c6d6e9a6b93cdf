"""NT-Xent, the train/validation split, configs and real contrastive training on a synthetic scene."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_shapes import make_scene, views_of

from byenc_ros.checkpoint import EmbeddingModel, EncoderCheckpoint
from byenc_ros.preprocess import preprocess_batch
from byenc_ros.training import (
    PairSampler,
    TrainConfig,
    free_cpus,
    nt_xent_loss,
    split_train_val,
    train_encoder,
    validation_batches,
    validation_loss,
)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
# one thread: on the shared 2-core machine two contended threads ran ~10x slower than one
TINY = {
    "num_points": 64, "batch_size": 16, "max_iterations": 40, "val_every": 5,
    "progress": False, "num_threads": 1,
}


def test_nt_xent_matches_hand_computed_values():
    anchors = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    # each row's positive has cosine 1, its two other-id rows cosine 0: -log(e / (e + 2))
    loss = nt_xent_loss(anchors, anchors.clone(), torch.tensor([0, 1]), temperature=1.0)
    assert loss.item() == pytest.approx(math.log(1 + 2 / math.e), rel=1e-6)

    # ids [0, 0, 1]: rows of id 0 exclude the other id-0 pair from their denominator (2 negatives),
    # rows of id 1 have 4 negatives; all negatives have cosine 0, positives cosine 1, tau = 0.5
    anchors = torch.tensor([[2.0, 0.0], [1.0, 0.0], [0.0, 3.0]])
    loss = nt_xent_loss(anchors, anchors.clone(), torch.tensor([0, 0, 1]), temperature=0.5)
    expected = (4 * math.log(1 + 2 * math.exp(-2)) + 2 * math.log(1 + 4 * math.exp(-2))) / 6
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_nt_xent_is_lower_for_aligned_pairs():
    generator = torch.Generator().manual_seed(0)
    anchors = torch.randn(16, 32, generator=generator)
    labels = torch.arange(16)
    aligned = nt_xent_loss(anchors, anchors + 0.05 * torch.randn(16, 32, generator=generator), labels, 0.1)
    unrelated = nt_xent_loss(anchors, torch.randn(16, 32, generator=generator), labels, 0.1)
    assert aligned.item() < 0.1 < unrelated.item()


def test_split_is_stratified_seeded_and_keeps_every_id_in_training():
    labels = np.repeat([3, 5, 9, 11], [20, 10, 3, 1])
    train, val = split_train_val(labels, 0.1, seed=4)
    assert len(np.intersect1d(train, val)) == 0 and len(train) + len(val) == len(labels)
    assert {y: int((labels[val] == y).sum()) for y in (3, 5, 9, 11)} == {3: 2, 5: 1, 9: 0, 11: 0}
    assert set(labels[train]) == {3, 5, 9, 11}
    again_train, again_val = split_train_val(labels, 0.1, seed=4)
    np.testing.assert_array_equal(val, again_val)
    assert not np.array_equal(val, split_train_val(labels, 0.1, seed=5)[1])


def test_pair_sampler_draws_other_observations_of_the_same_id():
    labels = np.repeat(np.arange(5), [6, 6, 6, 6, 1])
    sampler = PairSampler(np.arange(len(labels)), labels, np.random.default_rng(0))
    batches = sampler.epoch(8, drop_last=True)
    assert len(batches) == 3
    for anchors, positives in batches:
        assert (labels[anchors] == labels[positives]).all()
        assert ((anchors != positives) | (labels[anchors] == 4)).all()


def test_shipped_configs_load_and_unknown_keys_are_rejected(tmp_path: Path):
    default = TrainConfig.from_yaml(CONFIG_DIR / "train_default.yaml")
    assert default == TrainConfig()
    paper = TrainConfig.from_yaml(CONFIG_DIR / "train_paper.yaml")
    assert (paper.num_points, paper.epochs, paper.max_iterations, paper.val_every) == (1024, 300, None, 300)
    assert (paper.batch_size, paper.lr, paper.subsample_factor) == (64, 0.003, 0)
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_points: 64\nlearning_rate: 0.1\n")
    with pytest.raises(ValueError, match="bad.yaml: unknown training config keys \\['learning_rate'\\]"):
        TrainConfig.from_yaml(bad)


@pytest.fixture(scope="module")
def scene() -> tuple[list, list[np.ndarray], np.ndarray]:
    return make_scene(8, 12, seed=3, points_range=(300, 1500))


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory: pytest.TempPathFactory):
    _, points, labels = scene
    config = TrainConfig.from_dict(TINY)
    return config, train_encoder(points, labels, config, tmp_path_factory.mktemp("train"))


def read_log(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as stream:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(stream)]


def test_training_lowers_the_loss_and_writes_log_and_plot(trained):
    config, result = trained
    rows = read_log(result.log_csv_path)
    assert [int(r["iteration"]) for r in rows] == list(range(5, 41, 5))
    assert rows[-1]["train_loss"] < 0.5 * rows[0]["train_loss"]
    assert min(r["val_loss"] for r in rows) < rows[0]["val_loss"]
    assert all(b["elapsed_s"] >= a["elapsed_s"] for a, b in zip(rows, rows[1:], strict=False))
    assert result.loss_png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result.iterations == 40 and result.num_train + result.num_val == 96 and result.num_val == 8


def test_the_kept_checkpoint_is_the_lowest_validation_one(scene, trained):
    _, points, labels = scene
    config, result = trained
    rows = read_log(result.log_csv_path)
    best = min(rows, key=lambda r: r["val_loss"])
    checkpoint = EncoderCheckpoint.load(result.checkpoint_path, expected_arch="pointnet")
    assert checkpoint.iteration == result.best_iteration == int(best["iteration"])
    assert checkpoint.val_loss == pytest.approx(best["val_loss"], abs=1e-6)
    # the stored weights reproduce that validation loss
    inputs = torch.from_numpy(preprocess_batch(points, config.num_points, config.voxel_size, config.subsample_factor))
    _, val_idx = split_train_val(labels, config.val_fraction, config.seed)
    recomputed = validation_loss(
        checkpoint.build_encoder(),
        checkpoint.build_head(),
        inputs,
        torch.from_numpy(labels),
        validation_batches(labels, val_idx, config),
        config,
    )
    assert recomputed == pytest.approx(best["val_loss"], abs=1e-4)


def test_trained_encoder_retrieves_new_views_far_above_chance(scene, trained):
    objects, points, labels = scene
    _, result = trained
    model = EmbeddingModel.load(result.checkpoint_path, device="cpu")
    bank = model.embed(points)
    queries, query_ids = views_of(objects, 6, np.random.default_rng(99), points_range=(300, 1500))
    distances = ((model.embed(queries)[:, None, :] - bank[None, :, :]) ** 2).sum(-1)
    nearest = labels[np.argsort(distances, axis=1)[:, :10]]
    votes = np.array([np.bincount(row, minlength=len(objects)).argmax() for row in nearest])
    accuracy = float((votes == query_ids).mean())
    assert accuracy >= max(0.6, 4.0 / len(objects)), accuracy


def test_early_stopping_ends_at_the_first_validation_without_improvement(scene, tmp_path: Path):
    _, points, labels = scene
    config = TrainConfig.from_dict({**TINY, "max_iterations": 40, "val_every": 2, "patience": 1})
    result = train_encoder(points, labels, config, tmp_path)
    val = [r["val_loss"] for r in read_log(result.log_csv_path)]
    assert all(b < a for a, b in zip(val[:-1], val[1:-1], strict=False))  # each validation before the last improved
    assert result.iterations < 40, "early stopping never triggered: training ran to max_iterations"
    assert val[-1] >= min(val[:-1])  # it stopped at the first validation that did not improve
    assert result.iterations == 2 * len(val)


def test_dgcnn_trains_and_its_checkpoint_loads(scene, tmp_path: Path):
    _, points, labels = scene
    config = TrainConfig.from_dict({**TINY, "arch": "dgcnn", "max_iterations": 4, "val_every": 2})
    result = train_encoder(points[:48], labels[:48], config, tmp_path)
    assert len(read_log(result.log_csv_path)) == 2
    embeddings = EmbeddingModel.load(result.checkpoint_path, expected_arch="dgcnn").embed(points[:3])
    assert embeddings.shape == (3, 128) and np.isfinite(embeddings).all()


def test_free_cpus_leaves_out_the_cpus_other_processes_keep_busy():
    cpus = len(os.sched_getaffinity(0))
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cpus)]
    try:
        time.sleep(0.5)  # the spinners are running
        assert free_cpus() == 1
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def test_free_cpus_does_not_count_this_process_own_work():
    cpus, threads = len(os.sched_getaffinity(0)), torch.get_num_threads()
    free_while_idle = free_cpus()
    done = threading.Event()

    def multiply() -> None:
        torch.set_num_threads(cpus)
        a = torch.randn(1024, 1024)
        while not done.is_set():
            a @ a

    worker = threading.Thread(target=multiply)
    worker.start()
    try:
        time.sleep(0.2)
        # this process now keeps every CPU busy; other processes can only have got less CPU time
        assert free_cpus() >= free_while_idle
    finally:
        done.set()
        worker.join()
        torch.set_num_threads(threads)
