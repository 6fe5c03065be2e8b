"""Thin rclpy wrappers: one class per node, each module with a main()."""
