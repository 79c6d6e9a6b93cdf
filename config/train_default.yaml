# Fast CPU schedule of the per-scene encoder (the trainer's default; see scripts/benchmark_training.py).
# Measured choices are in the comments; keys are the fields of byenc_ros.training.TrainConfig.
arch: pointnet            # pointnet | dgcnn
encoder: {}               # backbone constructor kwargs (layer sizes); {} = the paper's sizes
num_points: 256           # points per observation after voxel 1 cm + farthest point sampling
voxel_size: 0.01          # metres
subsample_factor: 2       # masks above 2 x num_points points first thinned to that many, evenly (0 = the paper's)
batch_size: 64            # anchors per iteration; each gets one positive -> 128 clouds
lr: 0.003                 # Adam
temperature: 0.1          # NT-Xent tau
epochs: 300               # upper bound; max_iterations caps the CPU schedule first
max_iterations: 400
val_fraction: 0.1         # stratified by id, seeded
val_every: 50             # iterations between validations; the best-validation checkpoint is kept
patience: null            # validations without improvement before stopping early (null = never)
bn_calibration_batches: 4 # re-estimate BatchNorm statistics on 4 training batches before each validation
jitter_max: 0.03          # metres, per coordinate
rot_max_deg: 30.0         # per axis (X, Y, Z)
brightness_max: 0.4       # colour augmentation (not in the paper): per-cloud brightness x U(0.6, 1.4)
channel_gain_max: 0.2     #   and per-channel gains x U(0.8, 1.2), for lighting changes between trials
l2_normalize_embeddings: true
seed: 0
device: auto              # auto = CUDA when available, else CPU
num_threads: null         # torch CPU threads; null = the CPUs other processes leave idle when training starts (training.free_cpus)
progress: true
