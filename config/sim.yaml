# Parameters of the ssarm_sim node (ROS 2 params file): ssarm_sim --ros-args --params-file
# config/sim.yaml [--params-file config/case_b.yaml]. The same flat keys feed
# ssarm_sim.simulator.SimConfig.from_yaml(...). Every double is written with a decimal point
# (ROS parameters are typed). Physics choices and numbers: docs/simulator.md.
ssarm_sim:
  ros__parameters:
    # --- node -------------------------------------------------------------------------------
    real_time_factor: 1.0        # 1 = wall-clock pace, k = k times faster, 0 = as fast as it can
    lockstep: false              # each step waits for the /joint_commands answering the last state
    lockstep_timeout: 1.0        # wall s to wait for that answer before stepping anyway (warns)
    qos_depth: 10                # history depth of all publishers and the command subscription
    qos_reliable: true           # reliable (true) or best-effort (false) QoS
    frame_id: base_link          # frame of /ft_sensor/wrench
    clock_decimation: 1          # publish /clock every N steps
    timer_period: 0.001          # wall s between paced stepping callbacks (real_time_factor > 0)
    max_batch_steps: 1           # steps per callback at real_time_factor 0 (1: in-process
    #                              subscribers keep up; raise it when the sim has its own process)
    wait_for_subscribers: 0      # do not start before /joint_states has this many subscribers
    #                              (in lockstep also a /joint_commands publisher)
    wait_for_commands: false     # also wait for a /joint_commands publisher outside lockstep
    warn_period: 2.0             # wall s between repeated warnings of one kind

    # --- simulation -------------------------------------------------------------------------
    urdf_path: ''                # empty: config/ssarm3.urdf (the nominal model)
    dt: 0.001                    # s, physics and servo period
    gravity: 9.81                # m/s^2
    gui: false
    seed: 0
    scenario: paper              # paper | static | wiping | free | path/to/scenario.yaml
    force_scale: 1.0

    # Joint servo: PD in torque mode + nominal-URDF gravity feed-forward, saturated at the URDF
    # effort limits (60, 100, 60, 30 N m). ~60 rad/s bandwidth on the nominal diagonal inertia.
    kp: [3600.0, 1800.0, 3200.0, 650.0]     # N m/rad
    kd: [110.0, 55.0, 100.0, 20.0]          # N m s/rad
    gravity_feedforward: true

    # Encoders: 20-bit absolute (2 pi / 2^20 rad); velocity noise.
    encoder_resolution: 5.992112452678286e-06
    encoder_noise_std: 0.0                  # rad
    velocity_noise_std: 0.001               # rad/s
    # Joint torque sensors.
    jts_noise_std: [0.05, 0.05, 0.05, 0.05] # N m
    jts_bias: [0.0, 0.0, 0.0, 0.0]          # N m
    jts_resolution: 0.005                   # N m

    # Model mismatch: the TRUE robot's inertials versus the nominal URDF (about 10 %).
    true_mass_scale: [1.1, 0.9, 1.1, 0.9]
    true_inertia_scale: [1.1, 0.9, 1.1, 0.9]
    true_com_shift: [0.005, 0.0, 0.016,  0.009, 0.004, 0.0,  0.0, 0.005, 0.015,  0.0, 0.005, 0.02]

    # Disturbances (off here; the case files turn them on).
    disturbance_std: [0.0, 0.0, 0.0, 0.0]   # N m, Gaussian, link side
    disturbance_correlation_time: 0.0       # s, 0 = white
    friction: false                         # LuGre, link side
    lugre_sigma0: [100000.0, 100000.0, 100000.0, 100000.0]  # N m/rad
    lugre_sigma1: [316.0, 316.0, 316.0, 316.0]              # N m s/rad
    lugre_viscous: [1.0, 1.0, 0.6, 0.3]                     # N m s/rad
    lugre_coulomb: [1.5, 1.5, 1.0, 0.5]                     # N m
    lugre_stiction: [2.25, 2.25, 1.5, 0.75]                 # N m
    lugre_stribeck_velocity: [0.02, 0.02, 0.02, 0.02]       # rad/s
    backlash: false                         # dead-zone shaft between motor and link
    backlash_alpha: [0.05, 0.05, 0.05, 0.05]                # rad, as printed in the paper
    shaft_stiffness: [10000.0, 10000.0, 10000.0, 10000.0]   # N m/rad (paper: 10, see docs)
    shaft_damping: [5.0, 5.0, 5.0, 5.0]                     # N m s/rad
    motor_inertia: [0.3, 0.3, 0.15, 0.08]                   # kg m^2, reflected to the link

    # Table (present in scenarios that have one, e.g. wiping): top face at z = 0.
    table_position: [0.45, 0.0, -0.1]       # m, box centre
    table_rpy: [0.0, 0.0, 0.0]              # rad
    table_size: [0.6, 0.8, 0.2]             # m
    table_stiffness: 5000.0                 # N/m, k_e of eq. 40
    table_damping: 50.0                     # N s/m
    table_friction: 0.3                     # Coulomb coefficient
    table_friction_velocity: 0.005          # m/s, regularisation of the friction sign
