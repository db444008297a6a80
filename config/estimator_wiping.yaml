# The wiping task's estimator: load after config/estimator.yaml
#   ssarm_estimator --ros-args --params-file config/estimator.yaml \
#                   --params-file config/estimator_wiping.yaml
# The task presses on a table whose normal is +z of base_link and controls only the normal force,
# so it may ask for that one component: with one unknown the 4 joints give 3 of redundancy, and
# a stuck joint or a link disturbance costs less (docs/estimator.md, section 2c). The other
# components are reported as 0 and not estimated; the default estimator stays [force].
# Measured in the closed loop (calibrated, RMS error in % of 2 N, A / B / C / D): [fz] 5.3 /
# 110 / 9.0 / 12.9 against [force] 6.0 / 144 / 6.4 / 47: better in A and D, worse in C, since
# the table's friction along the stroke is a tangential force [fz] cannot represent.
# With the controller of 2026-12-15 07:30 (make demo-cases --calibrate --estimator-params-file
# THIS_FILE, docs/impedance.md): A 3.48 / B 91.2 / C 8.00 % / D wipes in the air; with the
# impedance's tare.moving: 7.97 / 29.0 / 8.48 / 59.8 % (against [force]: 3.95 / 67.0 / 5.40 %
# / in the air, and 5.83 / 29.4 / 5.45 / 66.3 %).
ssarm_estimator:
  ros__parameters:
    components: [fz]
