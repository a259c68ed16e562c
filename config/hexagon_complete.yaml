# Six robots (the four of Sec. 5.1 and two more), regular hexagon, complete graph.
# Same gains as thesis_sim.yaml except switching.b_s = 150 (the complete graph is stiffer: L has eigenvalue 6).
/**:
  ros__parameters:
    robots: [r1, r2, r3, r4, r5, r6]
    mass: [6.7, 3.4, 3.4, 4.2, 5.0, 3.8]  # kg
    inertia: [0.1, 0.4, 0.075, 0.2, 0.15, 0.12]  # kg m^2
    com_offset: [0.1, 0.25, 0.12, 0.075, 0.15, 0.05]  # m
    wheel_radius: [0.0325]                # m (not given for the simulation; experiment value)
    half_track: [0.135]                   # m
    gear_ratio: [1.0]
    uncertainty: 0.8
    scheme: apbvc
    graph: complete
    shape: polygon
    shape_size: 1.0                       # m, side of the hexagon
    initial_box: 3.0                      # m, seeded initial positions in a 3 m x 3 m box
    seed: 0
    duration: 60.0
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
      b_s: 150.0
      k_p: 50.0
      k_d: 8.0
      headings: [0.0, 1.5707963267948966]
      delta_m: 1.0e-4
      eps_v: 1.0e-3
      heading_tol: 1.0e-3
      rate_tol: 1.0e-2
      min_dwell: 0.5
      stop_speed: 0.01
    robust:
      eta: 10.0
      rho: 1.0
      eps_r: 1.0e-3
      eps_s: 1.0e-3
      sliding: equivalent
      leak_norm: robot
