"""Reference trial -> MODEL_DIR: instance map -> partial observations -> per-scene encoder -> memory bank."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from byenc_ros.bank import MemoryBank
from byenc_ros.checkpoint import EmbeddingModel
from byenc_ros.frames import Frame
from byenc_ros.mapping import InstanceMap, MapConfig, draw_top_down
from byenc_ros.scene_model import BANK_NAME, MAP_DIR, REFERENCE_VIEWS_NAME
from byenc_ros.training import TrainConfig, train_encoder
from byenc_ros.visibility import ReferenceViewRecorder

CONFIG_NAME = "train_config.yaml"
SUMMARY_NAME = "training_summary.json"
BANK_BATCH = 256


@dataclass
class TrainingSummary:
    """What `train_scene_model` did, written as training_summary.json."""

    arch: str
    instances: int
    observations: int
    frames: int
    best_iteration: int
    best_val_loss: float
    iterations: int
    map_s: float
    train_s: float
    bank_s: float
    device: str
    threads: int



def train_scene_model(
    frames: Iterable[Frame], out_dir: Path, config: TrainConfig, map_config: MapConfig = MapConfig()
) -> TrainingSummary:
    """Reference trial -> MODEL_DIR (layout: byenc_ros.scene_model)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    views = ReferenceViewRecorder()
    instance_map = InstanceMap(map_config).integrate_all(views.recorded(frames))
    if len(instance_map.instance_ids) < 2:
        raise ValueError(f"the reference trial shows {len(instance_map.instance_ids)} instance(s); need >= 2")
    instance_map.save(out_dir / MAP_DIR)
    views.views().save(out_dir / REFERENCE_VIEWS_NAME)
    draw_top_down(instance_map.instance_clouds(), out_dir / MAP_DIR / "instance_map.png", "reference map")
    map_s = time.perf_counter() - started
    (out_dir / CONFIG_NAME).write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))

    observations = instance_map.observations
    points = [o.points for o in observations]
    labels = np.array([o.instance_id for o in observations], np.int64)
    result = train_encoder(points, labels, config, out_dir)

    started = time.perf_counter()
    embedding = EmbeddingModel.load(result.checkpoint_path, device=config.device)
    bank = MemoryBank(embedding.embed(points, batch_size=BANK_BATCH), labels, instance_map.centroids())
    bank.save(out_dir / BANK_NAME)
    summary = TrainingSummary(
        arch=config.arch, instances=len(instance_map.instance_ids), observations=len(observations),
        frames=instance_map.frames_integrated, best_iteration=result.best_iteration,
        best_val_loss=float(result.best_val_loss), iterations=result.iterations, map_s=map_s,
        train_s=result.elapsed_s, bank_s=time.perf_counter() - started, device=result.device,
        threads=result.threads,
    )
    (out_dir / SUMMARY_NAME).write_text(json.dumps(asdict(summary), indent=2))
    return summary
