"""ROS 2 (rclpy): the only package that touches rclpy and the ROS message types."""
