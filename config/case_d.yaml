# Disturbance case D (paper section 3.4): Gaussian torques, LuGre friction and backlash.
/**:
  ros__parameters:
    disturbance_std: [0.27, 0.27, 0.27, 0.27]
    friction: true
    backlash: true
