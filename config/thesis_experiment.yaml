# Thesis experiment, Sec. 5.2: one large and two small WMRs, ring graph, isosceles triangle.
# Measured parameters from the thesis; mocap at 240 Hz with pose noise, velocities from
# numerical differentiation and filtering, as in the experiment. k_s and phi_stop as in the
# thesis (65 / 75, 0.01); the other gains are our choice (docs/theory.md, gains).
#
# Also the lab configuration, torque (effort) drivers: docs/real-robots.md, "The lab
# walk-through". The same file configures every node (--params-file); the controller reads
# the vrpn_mocap topics with `-p pose_input:=per_robot`. Velocity-controlled bases
# (diff_drive_controller, cmd_vel): config/thesis_experiment_velocity.yaml.
/**:
  ros__parameters:
    robots: [large, small1, small2]
    mass: [4.74, 3.48, 3.48]              # kg
    inertia: [0.114, 0.0332, 0.0332]      # kg m^2
    com_offset: [0.100, 0.055, 0.055]     # m
    wheel_radius: [0.0325, 0.0325, 0.0325]  # m
    half_track: [0.135, 0.100, 0.100]     # m, c
    gear_ratio: [51.0, 18.0, 18.0]
    uncertainty: 0.8
    scheme: apbvc
    graph: ring
    shape: isosceles
    shape_size: 1.0                       # m, base
    shape_height: 0.8                     # m, apex above the base midpoint
    initial_box: 3.0
    seed: 0
    duration: 40.0
    control_rate: 240.0                   # Hz, VICON rate
    plant_rate: 1000.0
    wheel_torque_limit: 1.5               # N m per wheel at the shaft (motor limit x gear)
    restart_ratio: 100.0
    sync_tolerance: 0.002                 # s: per-body stamps this close form one frame
    mocap:
      position_noise: 0.0005              # m (0.5 mm)
      yaw_noise: 0.0017453292519943296    # rad (0.1 deg)
      topic_pattern: /vrpn_mocap/{body}/pose   # vrpn_mocap's names (pose_input: per_robot)
      bodies: [large, small1, small2]     # rigid bodies as named in the VICON/Motive project
    driver:
      output: effort                      # wheel torques on <robot>/wheel_cmd
      torque_constant: 0.1                # N m/A, motor k_t
      watchdog_periods: 2.0               # zero after 2 periods (8.3 ms) without input
    velocity:
      source: differentiate
      window: 8                           # least-squares slope over 8 poses (15 ms delay)
      filter_hz: 20.0
    time_varying:
      k_s: 65.0
      phi_stop: 0.01
      b_s: 60.0
      k_p: 5.0
      k_d: 3.0
      omega_o: 3.0
      heading0: 0.0
      gamma: 3.0
      stop_speed: 0.02
    switching:
      k_s: 75.0
      phi_stop: 0.01
      b_s: 60.0
      k_p: 2.0
      k_d: 0.5
      headings: [0.0, 1.5707963267948966]
      delta_m: 1.0e-3
      eps_v: 1.0e-2
      heading_tol: 1.0e-2
      rate_tol: 0.1
      min_dwell: 0.5
      stop_speed: 0.02
    robust:
      eta: 5.0
      rho: 1.0
      eps_r: 1.0e-3
      eps_s: 5.0e-3
      leak_norm: robot
