"""ssarm_sim: PyBullet simulator of the SS-arm III with joint torque sensors and disturbances."""
