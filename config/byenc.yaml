# Parameters of the live nodes (mapper, encoder, association; `pipeline` runs all three with these names).
# ros2 run byenc_ros mapper --ros-args --params-file config/byenc.yaml [-p name:=value ...]
# Read once at start (read-only); a value outside its range stops the node with a line naming it. Each comment
# is the parameter's description (ros2 param describe). Topic names are relative: camera/pose is /camera/pose in
# the root namespace and /robot1/camera/pose with `--ros-args -r __ns:=/robot1`.

/**/mapper:
  ros__parameters:
    # input color image topic: sensor_msgs/Image, or CompressedImage when the name ends in /compressed (depth: /compressedDepth), as image_transport names them
    color_topic: "camera/color/image_raw"
    # input depth image topic: sensor_msgs/Image, or CompressedImage when the name ends in /compressed (depth: /compressedDepth), as image_transport names them
    depth_topic: "camera/depth/image_raw"
    # input instances image topic: sensor_msgs/Image, or CompressedImage when the name ends in /compressed (depth: /compressedDepth), as image_transport names them
    instances_topic: "camera/instances/image_raw"
    # input CameraInfo topic
    camera_info_topic: "camera/color/camera_info"
    # input PoseStamped topic of the camera optical frame (pose_source pose)
    pose_topic: "camera/pose"
    # input nav_msgs/Odometry topic of the robot base in world_frame (pose_source odometry)
    odometry_topic: "odom"
    # camera poses from a PoseStamped of the optical frame (pose) or from Odometry of the base plus camera_in_base (odometry) (one of: pose, odometry)
    pose_source: "pose"
    # pose_source odometry: x y z qx qy qz qw of the camera optical frame in the odometry's child frame (the base)
    camera_in_base: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # pose_source odometry: how long a frame waits for odometry past its stamp before it is dropped [s] (range [0.0, 60.0])
    pose_wait_s: 1.0
    # output: per-frame partial observations (camera frame)
    observations_topic: "byenc/observations"
    # output: fused instance clouds (world frame), latched
    instance_map_topic: "byenc/instances"
    # history depth of the sensor-data QoS input subscriptions (range [1, 1000])
    input_qos_depth: 10
    # history depth of the reliable observations publisher (range [1, 1000])
    output_qos_depth: 50
    # approximate-time sync: largest stamp difference within one frame [s] (range [0.0, 1.0])
    sync_slop_s: 0.02
    # messages per input topic kept while waiting for the frame's other topics (range [1, 10000])
    sync_queue_size: 30
    # valid depth points a mask needs to become an observation (range [1, 1000000])
    min_points: 50
    # nearest depth used [m] (range [0.0, 100.0])
    depth_min_m: 0.1
    # farthest depth used [m] (range [0.0, 100.0])
    depth_max_m: 6.0
    # voxel size of the fused instance clouds [m] (range [0.001, 1.0])
    voxel_size_m: 0.01
    # consistent: a mask id is one object through the trial; per_frame: a per-frame segmenter's labels, associated in 3D (one of: consistent, per_frame)
    instance_ids: "consistent"
    # seconds between instance map updates (only when the map changed) (range [0.01, 3600.0])
    instance_map_period_s: 1.0
    # frame id of the instance map (the frame of the camera poses)
    world_frame: "map"
    # trained scene model directory: with it, every frame also checks the reference objects' old places (free / occupied, for removed vs unseen); empty: no checks
    model_dir: ""
    # output: place checks so far (JSON), latched, with the instance map
    place_checks_topic: "byenc/place_checks"
    # frame id of the observations when the colour image has none
    camera_frame: "camera_color_optical_frame"
    # output (instance_ids per_frame): merged and kept instances (JSON), latched, with the instance map
    instance_merges_topic: "byenc/instance_merges"
    # output: frames seen, mapped and missing from the input's stamp sequence (JSON), latched, with the instance map
    frame_counts_topic: "byenc/frame_counts"
    # bad-input warnings of one kind are shown at most once per this period [s] (range [0.0, 86400.0])
    warning_period_s: 5.0

/**/encoder:
  ros__parameters:
    # trained scene model directory written by `trainer` (checkpoint + memory bank)
    model_dir: ""
    # memory-bank neighbours per observation (range [1, 1000])
    k: 10
    # torch device: auto (CUDA when available), cpu, cuda or cuda:N
    device: "auto"
    # torch CPU threads (0: torch's default, one per core); one frame's batch is small, and on a busy CPU more threads were 10x slower (190 vs 15 ms per frame, 2 cores) (range [0, 256])
    torch_threads: 1
    # input: per-frame partial observations
    observations_topic: "byenc/observations"
    # output: per-frame neighbour reference ids and distances (JSON)
    votes_topic: "byenc/votes"
    # history depth of the reliable observations subscription (range [1, 1000])
    qos_depth: 50
    # votes messages kept (reliable, transient local) for an association node that starts late or restarts mid-trial (range [1, 1000])
    votes_history: 300
    # bad-input warnings of one kind are shown at most once per this period [s] (range [0.0, 86400.0])
    warning_period_s: 5.0

/**/association:
  ros__parameters:
    # trained scene model directory written by `trainer` (reference ids, centroids, clouds)
    model_dir: ""
    # bye (Hungarian on vote shares), bye-majority (majority vote), bye+<provider> (A = A_BYE + weight * A_other with A_other from the fused instance clouds) or <provider> alone (one of: bye, bye-majority, bye+appearance, bye+clip, appearance, clip)
    method: "bye+appearance"
    # w in A = A_BYE + w * A_other (1 = the paper's plain sum) (range [0.0, 1000.0])
    weight: 0.15
    # open_clip weights on disk, for the clip methods
    clip_weights: ""
    # input: per-frame votes (JSON)
    votes_topic: "byenc/votes"
    # input: fused instance clouds of the new trial (world frame)
    instance_map_topic: "byenc/instances"
    # output: associations payload (JSON), reliable + transient local
    associations_topic: "byenc/associations"
    # output: MarkerArray, a label per new object and a line to its reference object's old position
    markers_topic: "byenc/association_markers"
    # std_srvs/Trigger service that publishes the final assignment
    finalize_service: "byenc/finalize"
    # most running (final: false) updates per second; sent when votes or the instance map changed (range [0.1, 1000.0])
    publish_rate_hz: 50.0
    # publish the final assignment after this long without votes [s] (range [0.1, 86400.0])
    idle_timeout_s: 5.0
    # open world: new instances that are none of the reference objects (novelty score above the threshold calibrated on the reference bank; in the final message also a cloud that does not fit its match's) take no reference id
    novelty: true
    # a matched object whose registered motion carries its centroid farther than this is moved [m] (range [0.0, 100.0])
    moved_threshold_m: 0.1
    # input: the mapper's checks of the reference objects' old places (removed vs unseen)
    place_checks_topic: "byenc/place_checks"
    # input: a per_frame mapper's merged and kept instances
    instance_merges_topic: "byenc/instance_merges"
    # input: the mapper's frame counts (frames_dropped = frames seen or missing - frames voted on)
    frame_counts_topic: "byenc/frame_counts"
    # frame id of the markers
    world_frame: "map"
    # history depth of the reliable, transient-local votes subscription (at least the encoder's votes_history: a restarted node gets that many at once) (range [1, 1000])
    qos_depth: 300
    # directory of the votes journal (<node name>.votes.jsonl); empty: $ROS_HOME/byenc_ros (~/.ros/byenc_ros)
    state_dir: ""
    # resume the tallies from an open journal of the same model and trial; false: start afresh (the old journal is kept as *.old)
    resume: true
    # a resumed journal continues only when the first votes received lie in its trial and at most this long after its last ones [s] (range [0.0, 86400.0])
    resume_gap_s: 60.0
    # std_srvs/Trigger service that drops the tallies and the journal (a new trial)
    reset_service: "byenc/reset"
    # bad-input warnings of one kind are shown at most once per this period [s] (range [0.0, 86400.0])
    warning_period_s: 5.0
