# fbg_tendon — 210 mm tendon-driven continuum manipulator: 3 fibres × 8 FBGs on a Hyperion
# interrogator, 4 tendons on Maxon motors driven by Elmo drives (tendon tension from the motor
# current). Estimators: FBG shape + rigid-link and Cosserat tip force (docs/estimators.md).
# tendons.tension_range_N: per-tendon tension range the models are validated over (0.5 N
# pretension … 8 N above 1.5 N, ≈ the Elmo drives' rated current): bench/fbg.py's simulator spans it.
robot: fbg_tendon
description: continuum manipulator, Hyperion FBG stream + 4 Elmo tendon drives on can0

buses:
  can0:
    interface: socketcan
    channel: can0
    bitrate: 1000000

cycle:
  rate_hz: 200                  # SYNC every 5 ms; a cycle = the 4 tendon drives' TPDOs
  deadline_ms: 4.5
  idle_rate_hz: 10
  sync_bus: can0

sources:
  - name: tendons
    driver: cia402
    bus: can0
    max_age_ms: 25
    heartbeat_timeout_ms: 350
    nodes:                      # Elmo: position + current (‰ of 0x6075) + statusword on SYNC
      - {name: tendon1, node_id: 1, profile: elmo, counts_per_turn: 2048, gear_ratio: 4.4, torque_constant: 0.0136, rated_current_ma: 1000}
      - {name: tendon2, node_id: 2, profile: elmo, counts_per_turn: 2048, gear_ratio: 4.4, torque_constant: 0.0136, rated_current_ma: 1000}
      - {name: tendon3, node_id: 3, profile: elmo, counts_per_turn: 2048, gear_ratio: 4.4, torque_constant: 0.0136, rated_current_ma: 1000}
      - {name: tendon4, node_id: 4, profile: elmo, counts_per_turn: 2048, gear_ratio: 4.4, torque_constant: 0.0136, rated_current_ma: 1000}
  - name: fbg
    driver: hyperion
    host: 127.0.0.1             # the interrogator's address (the emulator serves here in sim/demo)
    command_port: 51971
    stream_port: 51972
    scan_rate_hz: 200           # #SetLaserScanSpeed at start-up
    cycle: false                # scans update the state; the drives' SYNC paces the cycle
    max_age_ms: 25
    window_nm: 1.5              # peak → grating: nearest nominal within ±1.5 nm
    gratings:                   # fibre f (120° apart), site s (8 along the 210 mm)
      - {name: f1_s1, channel: 1, nominal_nm: 1520.0}
      - {name: f1_s2, channel: 1, nominal_nm: 1525.0}
      - {name: f1_s3, channel: 1, nominal_nm: 1530.0}
      - {name: f1_s4, channel: 1, nominal_nm: 1535.0}
      - {name: f1_s5, channel: 1, nominal_nm: 1540.0}
      - {name: f1_s6, channel: 1, nominal_nm: 1545.0}
      - {name: f1_s7, channel: 1, nominal_nm: 1550.0}
      - {name: f1_s8, channel: 1, nominal_nm: 1555.0}
      - {name: f2_s1, channel: 2, nominal_nm: 1520.0}
      - {name: f2_s2, channel: 2, nominal_nm: 1525.0}
      - {name: f2_s3, channel: 2, nominal_nm: 1530.0}
      - {name: f2_s4, channel: 2, nominal_nm: 1535.0}
      - {name: f2_s5, channel: 2, nominal_nm: 1540.0}
      - {name: f2_s6, channel: 2, nominal_nm: 1545.0}
      - {name: f2_s7, channel: 2, nominal_nm: 1550.0}
      - {name: f2_s8, channel: 2, nominal_nm: 1555.0}
      - {name: f3_s1, channel: 3, nominal_nm: 1520.0}
      - {name: f3_s2, channel: 3, nominal_nm: 1525.0}
      - {name: f3_s3, channel: 3, nominal_nm: 1530.0}
      - {name: f3_s4, channel: 3, nominal_nm: 1535.0}
      - {name: f3_s5, channel: 3, nominal_nm: 1540.0}
      - {name: f3_s6, channel: 3, nominal_nm: 1545.0}
      - {name: f3_s7, channel: 3, nominal_nm: 1550.0}
      - {name: f3_s8, channel: 3, nominal_nm: 1555.0}

estimators:
  - name: fbg_rigid             # rigid-link model, eqs. 3-14
    type: fbg_rigid
    tendons: {pulley_radius_m: 0.005, tension_std_N: 0.02, tension_range_N: [0.5, 9.5]}
  - name: fbg_cosserat          # Cosserat model, eqs. 15-21; also publishes fbg/shape
    type: fbg_cosserat
    tendons: {pulley_radius_m: 0.005, tension_std_N: 0.02, tension_range_N: [0.5, 9.5]}

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7450"]
  multicast_scouting: false

publish:
  encoding: binary
  health_rate_hz: 5

sim:
  plant: fbg_tendon             # Kirchhoff rod solved by shooting; tip forces at 0°, 90°, 180°
  sync: produce
  heartbeat_ms: 100
  seed: 1
  scenario: default
