# Disturbance case C (paper section 3.3): case A plus backlash, the dead-zone shaft of
# eqs. 37-38 with alpha = 0.05 rad as printed. The shaft stiffness is the realistic default of
# sim.yaml (1e4 N m/rad), not the printed k_s = 10 N m/rad (2.3 rad of twist under gravity);
# see docs/simulator.md.
/**:
  ros__parameters:
    disturbance_std: [0.27, 0.27, 0.27, 0.27]
    friction: false
    backlash: true
