# The paper's schedule (Sec. IV-C) for GPU machines: 1024 points, 300 epochs, validation every
# 300 iterations, Adam lr 0.003, 64 anchors + 64 positives per batch.
arch: pointnet
encoder: {}
num_points: 1024
voxel_size: 0.01
subsample_factor: 0         # the paper's sampling: voxel grid + farthest point sampling of the whole mask
batch_size: 64
lr: 0.003
temperature: 0.1
epochs: 300
max_iterations: null
val_fraction: 0.1
val_every: 300
patience: null
bn_calibration_batches: 4   # precise BatchNorm statistics before each validation (not in the paper)
jitter_max: 0.03
rot_max_deg: 30.0
# Colour augmentation is not in the paper (set both to 0 for the paper's exact augmentation); it
# keeps the encoder robust to lighting / exposure / white-balance changes between the trials.
brightness_max: 0.4
channel_gain_max: 0.2
l2_normalize_embeddings: true
seed: 0
device: auto
num_threads: null
progress: true
