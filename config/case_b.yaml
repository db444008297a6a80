# Disturbance case B (paper section 3.2): case A plus LuGre joint friction (eqs. 35-36).
# The LuGre parameters (sigma0 = 1e5 N m/rad, Coulomb/stiction/viscous/Stribeck terms) are the
# defaults of sim.yaml; see docs/simulator.md for the choice versus the paper's sigma0 = 0.5.
/**:
  ros__parameters:
    disturbance_std: [0.27, 0.27, 0.27, 0.27]
    friction: true
    backlash: false
