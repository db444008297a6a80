"""ssarm_force_estimator: external force estimation from joint torque sensors for ROS 2."""
