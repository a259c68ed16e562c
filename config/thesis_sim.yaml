# Thesis simulation, Sec. 5.1: four WMRs, ring graph, 1 m square.
# k_s and phi_stop per scheme family as in the thesis (500 / 1e-5 time-varying,
# 200 / 2e-5 switching). The other gains are not given in the thesis; they are our choice,
# explained in docs/theory.md (gains) and reproduced by `make test`.
/**:
  ros__parameters:
    robots: [wmr1, wmr2, wmr3, wmr4]
    mass: [6.7, 3.4, 3.4, 4.2]            # kg
    inertia: [0.1, 0.4, 0.075, 0.2]       # kg m^2 about the geometric centre
    com_offset: [0.1, 0.25, 0.12, 0.075]  # m, d_i
    wheel_radius: [0.0325]                # m (not given for the simulation; experiment value)
    half_track: [0.135]                   # m
    gear_ratio: [1.0]
    uncertainty: 0.8
    scheme: apbvc
    graph: ring
    shape: polygon
    shape_size: 1.0                       # m, side of the square
    initial_box: 3.0                      # m, seeded initial positions in a 3 m x 3 m box
    seed: 0
    duration: 30.0
    control_rate: 240.0                   # Hz
    plant_rate: 1000.0                    # Hz (RK4 sub-steps: ceil(1000 / 240) = 5)
    restart_ratio: 100.0
    velocity:
      source: plant
      filter_hz: 20.0
    time_varying:
      k_s: 500.0
      phi_stop: 1.0e-5
      b_s: 300.0
      k_p: 5.0
      k_d: 3.0
      omega_o: 3.0
      heading0: 0.0
      gamma: 3.0
      stop_speed: 0.01
    switching:
      k_s: 200.0
      phi_stop: 2.0e-5
      b_s: 100.0
      k_p: 50.0
      k_d: 8.0
      headings: [0.0, 1.5707963267948966]
      delta_m: 1.0e-4
      eps_v: 1.0e-3
      heading_tol: 1.0e-3
      rate_tol: 1.0e-2
      min_dwell: 0.5
      # ours (0: the thesis's step set-point (4.1)): each set-point change is followed as a
      # 0.6 s minimum-jerk transition, peak turn rate 4.9 instead of 8.8 rad/s, so the
      # leak RPBSC's sliding term absorbs is smaller; converges under delayed mocap frames
      # (docs/theory.md, discrete-time choices)
      turn_time: 0.6
      stop_speed: 0.01
    robust:
      eta: 10.0
      rho: 1.0
      eps_r: 1.0e-3
      eps_s: 1.0e-3
      sliding: equivalent
      leak_norm: robot
