# Fast CPU schedule for DGCNN (`trainer --arch dgcnn` without --config). Keys not set here take the
# defaults of config/train_default.yaml (byenc_ros.training.TrainConfig). A DGCNN iteration costs about
# 1.7x a PointNet one; 400 iterations keep a scene of 3000-4000 observations under 6 minutes on 2 cores.
arch: dgcnn
max_iterations: 400
