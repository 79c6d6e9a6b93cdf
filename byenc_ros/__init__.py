"""byenc_ros: BYE (Build Your Encoder) object association for ROS 2."""
