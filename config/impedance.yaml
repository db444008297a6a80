# Parameters of the ssarm_impedance node (ROS 2 params file):
#   ssarm_impedance --ros-args --params-file config/impedance.yaml [-p feedback:=ft_sensor]
# Names, meanings and the validation rules: ssarm_impedance/config.py and docs/impedance.md.
# Every double is written with a decimal point (ROS parameters are typed). The table, wiping line
# and start pose match the `wiping` scenario of config/sim.yaml (table top at z = 0).
ssarm_impedance:
  ros__parameters:
    # --- wiring (read-only) -----------------------------------------------------------------
    feedback: estimated          # estimated (/estimated_wrench) | ft_sensor | none
    mode: admittance             # admittance (default) | paper (eq. 41 as printed)
    urdf_path: ''                # empty: config/ssarm3.urdf
    base_link: base_link
    tip_link: tool0
    autostart: true              # start the task on the first JointState (else call ~/start)

    # --- force task -------------------------------------------------------------------------
    control_period: 0.001        # s, nominal; the laws integrate the real stamp differences
    desired_force: 2.0           # N, F_d normal to the table (the paper's 2 N)
    desired_force_rate: 20.0     # N/s, ramp of the force reference (bumpless F_d changes)
    contact_threshold: 0.8       # N, contact is declared above this while approaching
    contact_debounce: 3          # samples above the threshold in a row (a time: this many
    #                              control periods of the force stamps, >= 3 samples)
    estimated_contact_debounce: 10  # the same with feedback estimated (0: contact_debounce):
    #                                 the estimate's noise crosses 0.8 N for a few samples in
    #                                 free space under joint disturbances (docs/impedance.md)
    max_force: 15.0              # N, beyond it: retract along the normal and stop with an error
    watchdog_timeout: 0.02       # s of sim time without a fresh wrench before holding position
    wrench_wait_timeout: 0.05    # s of wall time a JointState waits for its wrench

    # --- environment as the controller knows it ---------------------------------------------
    table:
      height: 0.0            # m, x_e of eq. 41 (also the position-only target with feedback none)
      stiffness: 5000.0      # N/m, k_e of eqs. 40-41; upper bound used by the gain check
      damping: 50.0          # N s/m, d_e while the tool moves into it (contact model's fit)

    # --- motion -----------------------------------------------------------------------------
    tare:                      # re-zero the force estimate just above the table
      height: 0.005            # m above table.height where the approach pauses (0: no pause)
      settle_time: 0.0         # s still at the pause before the re-zeroing is requested
      duration: 0.2            # s of pause after the request (the estimator tares over its
      #                          tare_request_duration); the pause height is for the tool by the encoders
      estimated_duration: 2.0  # s of the still pause with feedback estimated (0: duration): at
      #                          least twice the estimator's tare_request_duration (1 s), so a
      #                          request up to that late still tares on the pause
      moving: false            # true: tare while descending at approach.search_speed (no stop;
      #                          joints with friction, docs/impedance.md); no contact is taken
      #                          for tare.duration after the request
      sticking_ratio: 1.5      # estimate std at rest / its lowest in motion above which the
      #                          tare is taken moving (friction holds joints; 0: tare.moving
      #                          alone decides; needs the estimate's std, contact_model)
      service: /ssarm_estimator/tare  # std_srvs/Trigger; empty: no call
    move:
      velocity_scale: 0.25    # joint move to the start: fraction of the URDF velocity limits
    approach:
      height: 0.03        # m above the table where the descent starts
      speed: 0.02         # m/s descent down to the tare pause
      search_speed: 0.01  # m/s descent after the tare pause, until contact
      max_depth: 0.02     # m below table.height: give up (error) without contact
      contact_margin: 0.01  # m above table.height: a force higher up is not a contact
      max_lead: 0.06      # s: the descent's command stays at most this many seconds of its
      #                     speed below the tool (encoders, less the offset at the start): a
      #                     starved or late controller slows the search instead of pressing on
      #                     (above the servo's ramp lag, 2 zeta / w_n = 31 ms here; 0: no limit)
      contact_after_tare: true  # feedback estimated: no contact before the tare is over (a
      #                           table above the tare height then trips max_force instead)
    wipe:
      start: [0.45, -0.1]     # m (x, y) in base_link
      end: [0.45, 0.1]        # m
      speed: 0.05             # m/s along the line
      acceleration: 0.25      # m/s^2 at each end of a stroke (also approach/lift ramps)
      strokes: 2              # start->end is one stroke, end->start the next
      settle_time: 0.5        # s in contact before the first stroke
      slide_velocity: 0.02    # rad/s, feedback estimated: warn if the joints carrying the normal
      #                         force move slower at wipe.speed along the line (with friction
      #                         they stick: the force is not observable; 0: no check)
    # Tangential scrub superposed on the tool target from the approach to the end of the wipe,
    # in the table plane along the direction that moves the joints carrying the normal force the
    # most (J^+ weighted by |J_i^T n|): keeps joints with friction sliding, so their friction is
    # the kinetic one and what a model gets wrong averages out (docs/impedance.md, "Keeping the
    # joints sliding"). Off by default.
    dither:
      amplitude: 0.0          # m, largest amplitude (0: off)
      frequency: 5.0          # Hz
      joint_velocity: 0.0     # rad/s peak aimed for on the slowest normal-force joint (sizes
      #                         the amplitude, at most dither.amplitude; 0: amplitude as given)
      direction: [0.0, 0.0, 0.0]  # fixed direction in base_link; zeros: from the Jacobian
      ramp_time: 0.4          # s fade in/out
      force_share: 0.3        # normal-force joints: |J_i^T n| >= this x the largest
    lift:
      height: 0.05            # m above the table after lift-off
      speed: 0.05             # m/s
    retract:
      distance: 0.05       # m along the normal after an over-force
      speed: 0.05          # m/s

    # --- admittance along the normal: M x'' + B x' + K x = F_n - F_d + u_i, u_i' = K_i (F_n - F_d)
    # K = K_i = 0: the damper integrates the force error (no steady error), and the loop stays
    # type 1; a spring with integral action makes it type 2, which hunts against joint stiction
    # (docs/impedance.md, "Joint friction").
    admittance:
      mass: 1.0         # kg
      damping: 150.0    # N s/m (300 before the lead of rate_gain: its phase allows a faster loop)
      estimated_damping: 1500.0  # N s/m with feedback estimated (0: damping): a slower force
      #                            loop passes less of the estimate's noise (docs/impedance.md;
      #                            1200 until the tracking integral took the sag drift out)
      stiffness: 0.0    # N/m
      integral_gain: 0.0  # 1/s
      max_offset: 0.03  # m
      rate_gain: 1.3e-6  # m s/N, phase lead: + this x dF_n/dt on the height command (damps the
      #                    ringing above the loop's crossover, e.g. a backlashed shaft; 0: off;
      #                    the gain check includes it, with table.damping: docs/impedance.md)
      estimated_rate_gain: 0.0  # m s/N, the same with feedback estimated (its rate is noise)
      rate_time_constant: 0.0   # s, low-pass of the force rate (a noisy sensor; 0: none)
    # Feedback estimated: the force fed back is a stiffness fitted at contact (prior and upper
    # bound table.stiffness) x the tool's depth (encoders)
    # below a surface height identified online from the estimate while it is well determined
    # (its std, ~/wrench_std, within std_ratio of the lowest since the approach); it holds while
    # friction makes the estimate undetermined (docs/impedance.md, "Contact model").
    contact_model:
      enabled: false       # true needs table.stiffness within a few % of the real surface's:
      #                      off by default (docs/impedance.md, "Contact model: off by default")
      time_constant: 2.0   # s, forgetting of the surface height average
      std_ratio: 1.03      # an estimate with a larger std ratio does not update the surface
      delay: 10            # samples the estimate lags behind the encoders (its filter)
      stiffness_prior: 0.0  # > 0: fit k at contact with a prior of this std x table.stiffness;
      #                       0: k = table.stiffness, given (the ramp fit failed, docs/impedance.md)
      stiffness_range: 20.0  # fitted k within [table.stiffness / this, table.stiffness]
      std_topic: /ssarm_estimator/wrench_std  # WrenchStamped of the estimate's std ('' none)
    # Servo tracking error along the normal (encoders), high-passed, fed back into the command.
    tracking:
      gain: 0.5           # 0: off
      time_constant: 0.5  # s
      integral_time: 0.0  # s: from the first stroke on, + the integral of the tracking error's
      #                     change / this (the tool follows the law's height while the servo's
      #                     offset drifts along the stroke: sag, backlash; 0: off)
      estimated_integral_time: 0.1  # s, the same with feedback estimated (0: integral_time):
      #                     its slow law (estimated_damping) would follow that drift with a
      #                     force error of B x its rate (docs/impedance.md, "case C")
    # What the gain check assumes of the inner loop: the sim's servo as measured from the tool's
    # height command to its height in contact (fitted 87-88 rad/s, damping 1.36-1.38, plus one
    # sample; 60 rad/s / 0.9 until 2026-12-15 was per joint on the nominal inertia).
    inner_loop:
      natural_frequency: 88.0  # rad/s
      damping_ratio: 1.35
      delay: 10         # samples of force feedback delay (the estimator filter: ~8 ms)

    # --- inverse kinematics (damped least squares + null-space task) -------------------------
    ik:
      damping: 0.02             # m, largest DLS damping (ramps in near singularities)
      nullspace_gain: 0.2
      orientation_weight: 1.0   # keep the tool pointing down
      rest_weight: 0.05         # stay near the rest pose
      rest_pose: [0.0, 0.0, -1.2, -1.9]  # rad
      limit_margin: 0.05        # rad kept from every joint limit
      max_iterations: 1         # per control cycle (warm-started from the last command)

    # --- safety -----------------------------------------------------------------------------
    workspace:
      min: [0.1, -0.5, -0.05]   # m, box the tool target is clipped into
      max: [0.8, 0.5, 0.7]
    max_cartesian_step: 0.0005   # m per cycle (0.5 m/s at 1 kHz)
    max_joint_velocity_scale: 0.5  # joint step per cycle <= scale x velocity limit x period
