"""Live rclpy nodes: thin adapters between ROS topics and the pure core."""
