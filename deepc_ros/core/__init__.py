"""Pure numerics (numpy/scipy/osqp). Never imports rclpy."""
