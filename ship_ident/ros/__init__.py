"""ROS 2 nodes of ship_ident. Only this package imports rclpy; it translates messages and
parameters and leaves every computation to the pure-Python core."""
