# Disturbance case A (paper section 3.1): Gaussian disturbance torques at the joints.
# Load after sim.yaml: --params-file config/sim.yaml --params-file config/case_a.yaml
# std 0.27 N m: omega_k = tau_d,k - tau_d,k-1 then has variance 2 * 0.27^2 = 0.15 = the paper's
# R_w (eq. 34).
/**:
  ros__parameters:
    disturbance_std: [0.27, 0.27, 0.27, 0.27]
    friction: false
    backlash: false
