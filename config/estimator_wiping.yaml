# The wiping task's estimator: load after config/estimator.yaml
#   ssarm_estimator --ros-args --params-file config/estimator.yaml \
#                   --params-file config/estimator_wiping.yaml
# The task presses on a table whose normal is +z of base_link and controls only the normal force,
# so it asks for that one component: with one unknown the 4 joints give 3 of redundancy, and a
# stuck joint or a link disturbance costs less (docs/estimator.md, section 2c). The other
# components are reported as 0 and not estimated. The default estimator stays [force].
ssarm_estimator:
  ros__parameters:
    components: [fz]
