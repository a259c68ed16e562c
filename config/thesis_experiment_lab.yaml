# The thesis experiment (Sec. 5.2) as a lab model fitted to what the thesis reports:
# docs/results.md. Measured parameters, k_s and phi_stop from the thesis; mocap noise at
# 240 Hz, velocities differentiated from the poses, the wheel torque limit. The gains the
# thesis leaves open are chosen from its reported figures (each marked below: fitted to
# which figure, or predicted). Low / high uncertainty: U = 0.3 / 0.7 applied to every inertial
# parameter (m, I and d: Theta_hat = (1 - U)^2 Theta). Regenerate the comparison with
# `make results`.
/**:
  ros__parameters:
    robots: [large, small1, small2]
    mass: [4.74, 3.48, 3.48]              # kg
    inertia: [0.114, 0.0332, 0.0332]      # kg m^2
    com_offset: [0.100, 0.055, 0.055]     # m
    wheel_radius: [0.0325, 0.0325, 0.0325]  # m
    half_track: [0.135, 0.100, 0.100]     # m, c
    gear_ratio: [51.0, 18.0, 18.0]
    uncertainty: 0.7
    uncertainty_scope: parameters         # m, I and d each by (1 - U) (fitted, see docs)
    scheme: apbvc
    graph: ring
    shape: isosceles
    shape_size: 1.0                       # m, base
    shape_height: 0.8                     # m, apex above the base midpoint
    # The start (the thesis gives none): the robots placed by hand in a row, 0.5 m apart on a
    # line 22.5 deg from the mocap x axis, all facing 45 deg (formation error 1.13 m); each
    # seed moves every robot by the placement error initial_jitter (1 cm, 1 deg std).
    # Fitted: PBSC's average error and RPBSC's t_conv (docs/results.md)
    initial_x: [-0.462, 0.0, 0.462]       # m
    initial_y: [-0.191, 0.0, 0.191]       # m
    initial_yaw: [0.7854, 0.7854, 0.7854]  # rad
    initial_jitter: [0.01, 0.0175]        # m, rad: placement std per robot (1 cm, 1 deg)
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
    supervisor:
      pose_predict: twist                 # stop test on the average carried with the twist
    velocity:
      source: differentiate
      window: 8                           # least-squares slope over 8 poses (15 ms delay)
      filter_hz: 20.0
    time_varying:
      k_s: 65.0                           # thesis
      phi_stop: 0.01                      # thesis
      b_s: 21.0                           # fitted: PBVC average error (with omega_o)
      k_p: 5.0                            # chosen: heading loop stable with differentiated w
      k_d: 0.5                            # chosen: idem (k_d 3 limit-cycles the small WMRs)
      omega_o: 4.5                        # fitted: PBVC average error (omega_o / b_s)
      heading0: 0.0
      gamma: 0.02                         # fitted: APBVC t_conv ~8 s
      stop_speed: 0.02
    switching:
      k_s: 75.0                           # thesis
      phi_stop: 0.01                      # thesis
      b_s: 9.0                            # fitted: PBSC average error (with turn_time)
      k_p: 2.0
      k_d: 0.5
      turn_time: 1.0                      # fitted: PBSC average error (leak during the turn)
      headings: [0.0, 1.5707963267948966]
      delta_m: 1.0e-3
      eps_v: 1.0e-2
      heading_tol: 1.0e-2
      rate_tol: 0.1
      min_dwell: 0.5
      stop_speed: 0.02
    robust:
      eta: 5.0                            # >= |Theta_tilde| |w| (|w| <= 3 rad/s in a turn)
      rho: 1.0
      eps_r: 1.0e-3
      eps_s: 5.0e-3
      leak_norm: robot
