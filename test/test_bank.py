"""Memory bank: exact kNN against brute force, npz round trip, and the errors of bad bank files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from byenc_ros.bank import BANK_FORMAT, BankError, MemoryBank


def random_bank(entries: int = 600, dim: int = 24, instances: int = 12, seed: int = 0) -> MemoryBank:
    rng = np.random.default_rng(seed)
    ids = rng.integers(1, instances + 1, entries)
    centres = rng.normal(size=(instances + 1, dim)).astype(np.float32)
    embeddings = centres[ids] + 0.3 * rng.normal(size=(entries, dim)).astype(np.float32)
    centroids = {int(i): rng.uniform(-3, 3, 3) for i in range(1, instances + 1)}
    return MemoryBank(embeddings, ids, centroids)


def brute_force(bank: MemoryBank, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    diff = queries.astype(np.float64)[:, None, :] - bank.embeddings.astype(np.float64)[None, :, :]
    distances = np.sqrt((diff**2).sum(axis=2))
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return bank.instance_ids[order], np.take_along_axis(distances, order, axis=1)


def test_query_matches_brute_force() -> None:
    bank = random_bank(entries=3000, dim=32)
    queries = np.random.default_rng(1).normal(size=(70, 32)).astype(np.float32)
    ids, distances = bank.query(queries, k=10)
    expected_ids, expected_distances = brute_force(bank, queries, 10)
    assert ids.shape == (70, 10) and ids.dtype == np.int64
    assert distances.shape == (70, 10) and distances.dtype == np.float32
    np.testing.assert_array_equal(ids, expected_ids)
    np.testing.assert_allclose(distances, expected_distances, rtol=1e-5, atol=1e-5)
    assert (np.diff(distances, axis=1) >= 0).all()


def test_query_returns_entry_order_on_ties_and_caps_k() -> None:
    embeddings = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [5.0, 5.0]], dtype=np.float32)
    bank = MemoryBank(embeddings, np.array([4, 2, 3, 1]), {})
    ids, distances = bank.query(np.array([[0.9, 0.0]], dtype=np.float32), k=10)
    np.testing.assert_array_equal(ids, [[2, 3, 4, 1]])  # entries 1 and 2 tie: lower index first
    np.testing.assert_allclose(distances[0, :3], [0.1, 0.1, 0.9], atol=1e-6)
    one_ids, _ = bank.query(np.zeros((1, 2), dtype=np.float32), k=1)
    np.testing.assert_array_equal(one_ids, [[4]])
    empty_ids, empty_distances = bank.query(np.zeros((0, 2), dtype=np.float32), k=3)
    assert empty_ids.shape == (0, 3) and empty_distances.shape == (0, 3)


def test_query_rejects_bad_queries() -> None:
    bank = random_bank()
    with pytest.raises(ValueError, match="queries must be"):
        bank.query(np.zeros((2, 5), dtype=np.float32))
    with pytest.raises(ValueError, match="NaN"):
        bank.query(np.full((1, bank.dim), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="k must be"):
        bank.query(np.zeros((1, bank.dim), dtype=np.float32), k=0)


def test_construction_validates_inputs() -> None:
    with pytest.raises(ValueError, match="instance_ids"):
        MemoryBank(np.zeros((3, 4)), np.array([1, 2]), {})
    with pytest.raises(ValueError, match="non-empty"):
        MemoryBank(np.zeros((0, 4)), np.zeros(0, dtype=np.int64), {})
    with pytest.raises(ValueError, match="centroid of instance 5"):
        MemoryBank(np.zeros((1, 4)), np.array([5]), {5: [0.0, np.nan, 1.0]})


def test_save_load_round_trip(tmp_path: Path) -> None:
    bank = random_bank()
    path = tmp_path / "bank.npz"
    bank.save(path)
    loaded = MemoryBank.load(path, expected_dim=bank.dim)
    np.testing.assert_array_equal(loaded.embeddings, bank.embeddings)
    np.testing.assert_array_equal(loaded.instance_ids, bank.instance_ids)
    assert loaded.centroids.keys() == bank.centroids.keys()
    for instance_id, xyz in bank.centroids.items():
        np.testing.assert_array_equal(loaded.centroids[instance_id], xyz)
    assert loaded.reference_ids == bank.reference_ids == tuple(range(1, 13))
    queries = np.random.default_rng(3).normal(size=(5, bank.dim)).astype(np.float32)
    for got, want in zip(loaded.query(queries), bank.query(queries), strict=True):
        np.testing.assert_array_equal(got, want)
    assert [p.name for p in tmp_path.iterdir()] == ["bank.npz"]  # no temporary file left behind


def test_bank_arrays_are_read_only() -> None:
    bank = random_bank()
    with pytest.raises(ValueError):
        bank.embeddings[0, 0] = 1.0


def write_npz(path: Path, **overrides: object) -> None:
    arrays: dict[str, object] = {
        "format": np.array(BANK_FORMAT),
        "version": np.array(1),
        "dim": np.array(4),
        "embeddings": np.zeros((2, 4), dtype=np.float32),
        "instance_ids": np.array([1, 2]),
        "centroid_ids": np.array([1, 2]),
        "centroids": np.zeros((2, 3)),
    }
    arrays.update(overrides)
    np.savez(path, **{key: value for key, value in arrays.items() if value is not None})


@pytest.mark.parametrize(
    ("overrides", "problem"),
    [
        ({"format": np.array("byenc-observations/1")}, "format is byenc-observations/1"),
        ({"version": np.array(99)}, "version 99 is not supported"),
        ({"embeddings": None}, "missing \\['embeddings'\\]"),
        ({"dim": np.array(8)}, "do not match the stored dimension 8"),
        ({"embeddings": np.zeros((2, 4), dtype=np.float64)}, "float32"),
        ({"centroids": np.zeros((3, 3))}, "centroid table"),
        ({"embeddings": np.full((2, 4), np.inf, dtype=np.float32)}, "NaN or inf"),
        ({"instance_ids": np.array(["a", "b"])}, "instance_ids must be"),
        ({"instance_ids": np.array([{"pickled": 1}, None], dtype=object)}, "corrupt or unreadable"),
    ],
)
def test_foreign_or_inconsistent_bank_files_raise(tmp_path: Path, overrides: dict, problem: str) -> None:
    path = tmp_path / "bad.npz"
    write_npz(path, **overrides)
    with pytest.raises(BankError, match=problem) as error:
        MemoryBank.load(path)
    assert str(path) in str(error.value)


def test_dimension_mismatch_with_encoder(tmp_path: Path) -> None:
    path = tmp_path / "bank.npz"
    random_bank(dim=24).save(path)
    with pytest.raises(BankError, match="dimension 24 does not match the encoder's 128"):
        MemoryBank.load(path, expected_dim=128)


def test_missing_corrupt_and_truncated_files_raise(tmp_path: Path) -> None:
    with pytest.raises(BankError, match="no such file"):
        MemoryBank.load(tmp_path / "absent.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a memory bank" * 10)
    with pytest.raises(BankError, match="corrupt or unreadable"):
        MemoryBank.load(garbage)
    array_file = tmp_path / "array.npy"
    np.save(array_file, np.zeros(3))
    with pytest.raises(BankError, match="not an npz archive"):
        MemoryBank.load(array_file)
    full = tmp_path / "full.npz"
    random_bank().save(full)
    data = full.read_bytes()
    for fraction in (0.3, 0.9):
        truncated = tmp_path / f"truncated_{fraction}.npz"
        truncated.write_bytes(data[: int(len(data) * fraction)])
        with pytest.raises(BankError, match=str(truncated)):
            MemoryBank.load(truncated)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # inside the embeddings: caught by the zip CRC
    corrupt = tmp_path / "flipped.npz"
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(BankError, match="CRC"):
        MemoryBank.load(corrupt)
