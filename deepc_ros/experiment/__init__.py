"""ROS-free experiments on the simulator: scenarios, data collection, the closed loop."""
