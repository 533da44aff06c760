"""`cellguard ros2`: the cell as ROS 2 topics over rmw_zenoh's conventions, on the same Zenoh router."""
