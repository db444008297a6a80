# Parameters of the ssarm_estimator node (ROS 2 params file):
#   ssarm_estimator --ros-args --params-file config/estimator.yaml
# The same flat keys feed ssarm_force_estimator.estimation.EstimatorConfig.from_yaml(...).
# Every double is written with a decimal point (ROS parameters are typed). Derivations and
# measured accuracy of each method: docs/estimator.md.
ssarm_estimator:
  ros__parameters:
    # --- method -----------------------------------------------------------------------------
    method: kalman               # kalman | sise | momentum_observer | paper (docs/estimator.md)
    compensation: full           # nominal model removed first: none (pure TDE) | gravity | full
    # Constant inertia estimate M_bar (eq. 31 of the paper; used by `paper` and by
    # compensation none/gravity). Note: the paper's "lower bounds of the eigenvalues of M(q)"
    # are impossible for this arm: the URDF's M(q) has eigenvalues 0.013 ... 3.2 kg m^2.
    m_bar: [5.11, 4.06, 3.17, 1.25]
    # Noise variances per joint (1 or n values). The paper (eq. 34) uses 0.15 for both; in
    # paper mode they do not change the estimate at all (see docs/estimator.md, eq. 24).
    r_w: [0.000001]              # (N m)^2 per sample: change of the unmodelled torque
    r_v: [0.0025]                # (N m)^2: joint torque sensor noise (0.05 N m std)
    # kalman only: its model of the arm (docs/estimator.md, section 2b).
    force_rate: 3.0              # N/sqrt(s): random-walk prior of the wrench
    disturbance_variance: [0.075]  # (N m)^2 per sample: white joint torque the model does not
    #                                explain (the paper's R_w = 0.15 read as var(tau_d,k -
    #                                tau_d,k-1)); r_v is added to it
    velocity_variance: [0.000001]  # (rad/s)^2: noise of the measured joint velocity
    learn_velocity_noise: true   # replace velocity_variance by what a free-motion calibration
    #                              measures (lag-2 covariance of the residual's difference)
    learn_disturbance_noise: true  # replace disturbance_variance by the white joint torque
    #                                a free-motion calibration measures (docs/calibration.md)
    # A joint slower than stick_velocity may stick; its friction is then anything within
    # +- its stiction band: a torque variance band^2 / 3 x exp(-(qd / stick_velocity)^2),
    # so the filter leans on the joints that move (docs/estimator.md, section 2c).
    stiction_uncertainty: true
    stiction_torque: []          # N m per joint (1 or n values); empty: the calibrated Coulomb
    #                              + Stribeck coefficients (none before a calibration)
    stiction_memory: false       # true: a stuck joint's friction is one unknown while it
    #                              sticks (its variance grows with the stuck time): the estimate
    #                              is reported poorly determined instead of following the
    #                              holding torque; false: a fresh draw per sample (more accurate
    #                              on the benchmark, docs/estimator.md 2c)
    stick_velocity: 0.0          # rad/s: a joint slower than this may stick (the band's weight
    #                              exp(-(qd / stick_velocity)^2)); 0: from the calibrated
    #                              friction model (docs/estimator.md 2c)
    uncertain_force_std: 1.0     # N: flag poorly_determined (~/status WARN) above this std
    # A step of the wrench (contact made or broken) shows as an innovation the model's noise
    # does not explain: above the chi-square(n) quantile of jump_false_alarm the force prior
    # widens by jump_force_std^2 at that very sample, so the step is followed at once
    # instead of through the random walk's lag (docs/estimator.md, section 2d).
    jump_detection: true
    jump_false_alarm: 0.00001    # per sample: the noise taken for a jump (threshold 28.5, n = 4)
    jump_confirm_false_alarm: 0.001  # a detected jump is published only if the next sample's
    #                              innovation agrees with it (one-sided normal test at this tail,
    #                              3.09 sigma); else it is dropped: a false alarm is no spike
    jump_force_std: 5.0          # N: size of a force jump, added to each component's prior
    jump_consistency_time: 0.2   # s: running mean c of the normalised innovation (capped at
    #                              the threshold); the threshold scales by max(1, c / n), so a
    #                              chronically inconsistent model (uncalibrated) is no jump
    # A torque transient that accelerates the links (a backlash impact) is cancelled by the
    # residual only as far as M is right: min(|d tau|, |d (M qdd)|) per sample, held with a
    # decaying maximum, times transient_uncertainty is a torque std on every joint.
    transient_uncertainty: 0.2   # fraction of the transient (0: off)
    transient_time: 0.01         # s: time constant of the hold
    # Wrench components estimated: [force] (3) | [wrench] (6; needs n >= 6 joints) | any names
    # of fx fy fz tx ty tz. A task that knows its contact normal can ask for fewer, e.g. [fz]
    # (config/estimator_wiping.yaml): one unknown, n - 1 joints of redundancy.
    components: [force]
    singular_threshold: 0.05     # m: smallest singular value of J^T before damping

    # --- filter -----------------------------------------------------------------------------
    # Critically damped low-pass applied alike to the measured torque, the model torque and
    # the acceleration (filtered derivative of the measured velocity): delay order/(2 pi fc).
    cutoff: 40.0                 # Hz per section
    filter_order: 2              # 2 sections: 8.0 ms delay at 40 Hz

    # --- drift control ----------------------------------------------------------------------
    tare_duration: 0.1           # s averaged by the start-up tare
    tare_request_duration: 1.0   # s averaged by a requested tare (~/tare, ~/tare_from; 0:
    #                              tare_duration): a still arm's estimate has 0.12 N of noise
    #                              in a 0.1 s mean, 0.04 N in 1 s (docs/impedance.md, the tare)
    calibration: manual          # off | startup | manual (learn while `calibrating` is true)
    #                              | online (refine in use: docs/calibration.md)
    calibration_duration: 0.0    # s of start-up free motion fitted when calibration: startup
    calibration_terms: [offset, gravity, inertia, viscous, coulomb, stribeck]
    calibration_ridge: 0.0001
    coulomb_velocity: 0.01       # rad/s, smooth sign tanh(qd / v)
    stribeck_velocity: 0.05      # rad/s
    # A free-motion calibration chooses the pair (coulomb <= stribeck) from these by the
    # held-out residual of its fit (docs/calibration.md); [] keeps the two above.
    calibration_friction_velocities: [0.0025, 0.005, 0.01, 0.02, 0.05]
    calibrating: false           # set true while the tool is free: ros2 param set ... true
    calibration_file: ''         # loaded at start if it exists; ~/save_calibration writes it
    #                              (ssarm_calibrate writes such files too: docs/calibration.md)
    # calibration: online (after the start-up fit of calibration_duration s, if > 0): the
    # window of stamp time fitted, the refit period, and how long before / after a detected
    # contact a sample's equations are used only in the null space of J^T.
    online_calibration_window: 20.0
    online_calibration_period: 1.0
    online_calibration_guard: 0.2
    max_gap: 1.0                 # s: a larger stamp step restarts the filters (docs/ros.md)

    # --- contact (~/contact, ~/external_joint_torques; docs/ros.md) -------------------------
    # Contact begins when |F| or any external joint torque exceeds its threshold and ends when
    # all are below contact_release x theirs (each for contact_min_duration s).
    contact_force_threshold: 5.0   # N, on the tool force estimate
    contact_torque_threshold: []   # N m per joint (1 or n values); empty: contact_noise_multiple
    #                                x the residual noise std that r_v + disturbance_variance
    #                                predict through the low-pass, plus a slow joint's stiction
    #                                band (the kalman's stiction model)
    contact_noise_multiple: 8.0
    contact_release: 0.5
    contact_min_duration: 0.0      # s
    contact_inertia_error: 0.02    # relative inertia error: a joint's threshold grows with the
                                   # inertial torque M qdd (backlash impacts); 0: off
    contact_cusum: true            # also a two-sided CUSUM per joint on the residual with its
    #                                low-pass undone, whitened by the estimator's noise levels
    #                                (r_v + disturbance_variance, velocity_variance, or what its
    #                                calibration learned); drift: half the joint threshold
    contact_false_alarm_period: 3600.0  # s: mean time between false alarms its height is set
    #                                     for (on the noise model; docs/ros.md)

    # --- node -------------------------------------------------------------------------------
    # The arm (docs/ros.md): the urdf file if set, else robot_description (URDF XML), else the
    # /robot_description topic (latched, as robot_state_publisher publishes it) waited for up
    # to robot_description_timeout s, else the package's config/ssarm3.urdf with a warning.
    urdf: ''
    robot_description: ''
    robot_description_timeout: 5.0
    base_link: base_link
    tip_link: tool0
    frame: base                  # base (base_link) | tool (tip link)
    reliable: false              # false: sensor-data QoS (best effort); true for lockstep runs
    input_topic: /joint_states
    output_topic: /estimated_wrench
