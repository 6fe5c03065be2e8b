"""Pure physics models (numpy/pymunk). Never imports rclpy."""
