# Node-only parameters of the pbc_formation node suite, layered over a scenario file:
#
#   ros2 run pbc_formation controller --ros-args \
#       --params-file config/thesis_sim.yaml --params-file config/nodes_example.yaml
#
# Later files override earlier ones. The values below are the defaults unless marked.
# Every parameter, with its unit and range, is listed in docs/nodes.md.
/simulator:
  ros__parameters:
    lockstep: true              # changed: advance on commands (sim time; default false)
    lockstep_timeout: 1.0       # s of wall time before advancing without all commands
    cmd_timeout: 0.05           # s (sim time): older commands: the motor drivers brake
    mocap:
      latency: 0.0              # s, rounded to whole frames
      drop_rate: 0.0            # probability of a dropped frame (seeded)
      jitter: 0.0               # s: age of each measurement, uniform in [0, jitter) (seeded)
    brake:
      damping: 0.05             # N m s/rad: brake on a stop command / timeout (0: coast)
/controller:
  ros__parameters:
    pose_input: array           # array (mocap/poses) or per_robot (<robot>/pose)
    sync_tolerance: 0.001       # s: per-robot stamps this close form one frame
    diagnostics_rate: 10.0      # Hz: formation/diagnostics and formation/markers
    pose_timeout: 0.05          # s: no new pose frame -> zero torque, stale_input: true
    driver_timeout: 0.5         # s: driver heartbeat older -> missing, fleet held at rest
/**/driver:
  ros__parameters:
    use_sim_time: true          # changed: watchdog on the simulator's clock
    driver:
      torque_constant: 0.1      # N m/A
      current_limit: 0.0        # A (0: no limit)
      torque_limit: 0.0         # N m at the motor (0: no limit)
      watchdog_periods: 2.0     # control periods without valid input before zero torque
