"""Simulated scene -> trainer -> evaluate: real training on a small scene associates far above chance."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jsonschema
import pytest
import yaml

from byenc_ros.cli.evaluate import main as evaluate_main
from byenc_ros.cli.trainer import main as trainer_main
from byenc_ros.mapping import load_observations
from byenc_ros.scene_model import SceneModel
from byenc_ros.sim.simulator import Realism, simulate
from byenc_ros.wire import load_schema

TINY_TRAINING = {"arch": "pointnet", "num_points": 128, "batch_size": 32, "max_iterations": 120, "val_every": 20,
                 "progress": False, "seed": 0}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    # no near-duplicate groups: at 160x120 the 1-2.5 cm parts that tell copies apart are a pixel or two
    simulate(out, seed=12, frames=36, width=160, height=120, num_objects=14, realism=Realism(near_duplicates=False),
             add=0, remove=0)
    return out


@pytest.fixture(scope="module")
def model_dir(scene: Path) -> Path:
    config = scene / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_TRAINING))
    out = scene / "model"
    assert trainer_main(["--bag", str(scene / "reference"), "--out", str(out), "--config", str(config)]) == 0
    return out


def test_trainer_writes_a_complete_model_directory(model_dir: Path):
    for name in ("encoder.pt", "bank.npz", "train_config.yaml", "train_log.csv", "loss_curve.png",
                 "training_summary.json", "map/instances.npz", "map/observations.npz", "map/instance_map.png"):
        assert (model_dir / name).is_file(), name
    assert yaml.safe_load((model_dir / "train_config.yaml").read_text())["max_iterations"] == 120
    rows = list(csv.DictReader((model_dir / "train_log.csv").open()))
    losses = [float(r["train_loss"]) for r in rows]
    assert losses[-1] < losses[0]
    summary = json.loads((model_dir / "training_summary.json").read_text())
    best = min(rows, key=lambda r: float(r["val_loss"]))
    assert summary["best_iteration"] == int(best["iteration"])
    model = SceneModel.load(model_dir, device="cpu")
    assert len(model.bank) == summary["observations"] == len(load_observations(model_dir / "map/observations.npz"))
    assert set(model.bank.reference_ids) == set(model.reference_clouds)


def test_evaluate_associates_far_above_chance_and_writes_a_valid_payload(scene: Path, model_dir: Path, capsys):
    output, report = scene / "eval" / "associations.json", scene / "eval" / "report.json"
    assert evaluate_main(["--model", str(model_dir), "--bag", str(scene / "new"), "--gt", str(scene / "gt.json"),
                          "--output", str(output), "--report", str(report), "--method", "bye"]) == 0
    payload = json.loads(output.read_text())
    jsonschema.validate(payload, load_schema("associations"))
    assert payload["final"] is True and payload["method"] == "bye"
    gt = json.loads((scene / "gt.json").read_text())
    chance = 1.0 / len(SceneModel.load(model_dir, device="cpu").bank.reference_ids)
    rates = {name: r["correct"] / r["total"] for name, r in json.loads(report.read_text()).items()}
    assert rates["PointNet bye"] >= max(0.6, 5 * chance), rates
    matched = {o["new_id"]: o["reference_id"] for o in payload["objects"]}
    correct = sum(matched.get(o["new_id"]) == o["reference_id"] for o in gt["objects"])
    assert correct / len(gt["objects"]) == rates["PointNet bye"]
    assert "overall" in capsys.readouterr().out
    assert (scene / "eval" / "success.png").stat().st_size > 5_000


def test_bad_model_directories_give_clear_errors(scene: Path, model_dir: Path, tmp_path: Path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "encoder.pt").write_bytes((model_dir / "encoder.pt").read_bytes()[:200])
    assert evaluate_main(["--model", str(broken), "--bag", str(scene / "new")]) == 2
    assert "encoder.pt" in capsys.readouterr().err
