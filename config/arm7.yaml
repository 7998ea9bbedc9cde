# arm7 — the reference 7-DOF serial arm: one CiA 402 drive per joint (EPOS4 on the big joints,
# Elmo on the wrist), 1 kHz SYNC, one synchronous TPDO per drive. docs/config.md explains every key.
robot: arm7
description: 7-DOF serial arm, EPOS4 (joints 1-4) and Elmo (joints 5-7) drives on can0 at 1 Mbit/s

buses:
  can0:
    interface: socketcan        # real robot: SocketCAN can0 (link set up by systemd-networkd)
    channel: can0
    bitrate: 1000000
    receive_buffer: 1048576

cycle:
  rate_hz: 1000                 # SYNC period 1 ms
  deadline_ms: 0.9              # fire an incomplete cycle 0.9 ms after SYNC
  idle_rate_hz: 10              # invalid samples at 10 Hz while the bus is silent
  sync_bus: can0

sources:
  - name: drives
    driver: cia402
    bus: can0
    max_age_ms: 5               # joint samples older than 5 cycles are invalid
    heartbeat_timeout_ms: 350   # drives produce heartbeats every 100 ms
    configure: false            # true: gatewayd sets the drives up over SDO/NMT at start
                                # (motor data check, TPDO remap, 0x1017, NMT start; docs/canopen.md)
    heartbeat_producer_ms: 100  # configure: 0x1017 written to every drive
    limits_urdf: package:robots/arm7.urdf   # a position step faster than the URDF's velocity
                                            # limit allows is implausible: joint invalid that cycle
    nodes:
      # EPOS4: TPDO1 = position (i32) + current 0x30D1:02 (i32, mA) on every SYNC;
      #        TPDO2 = statusword + mode, on change (type 255)
      - {name: joint1, node_id: 1, profile: epos4, counts_per_turn: 4096, gear_ratio: 160, torque_constant: 0.0705}
      - {name: joint2, node_id: 2, profile: epos4, counts_per_turn: 4096, gear_ratio: 160, torque_constant: 0.0705}
      - {name: joint3, node_id: 3, profile: epos4, counts_per_turn: 4096, gear_ratio: 120, torque_constant: 0.0705}
      - {name: joint4, node_id: 4, profile: epos4, counts_per_turn: 4096, gear_ratio: 120, torque_constant: 0.0705}
      # Elmo: TPDO1 = position (i32) + current 0x6078 (i16, per-thousand of 0x6075) + statusword
      - {name: joint5, node_id: 5, profile: elmo, counts_per_turn: 16384, gear_ratio: 100, torque_constant: 0.036, rated_current_ma: 2000}
      - {name: joint6, node_id: 6, profile: elmo, counts_per_turn: 16384, gear_ratio: 100, torque_constant: 0.036, rated_current_ma: 2000}
      - {name: joint7, node_id: 7, profile: elmo, counts_per_turn: 16384, gear_ratio: 100, torque_constant: 0.036, rated_current_ma: 2000}

# Contact-wrench estimators (docs/estimators.md). The wrench acts ON the robot at the TCP origin,
# in base axes. The noise model comes from `gatewayd calibrate` on free-motion data (here: from
# bench/kalman_vs_gmo.py's calibration runs of the simulated arm, config/arm7_estimators.generated.yaml);
# Q_f and K_O are the tuning knobs; covariance_scale κ (the published covariance is κ·Σ) is calibrated
# on the bench's tuning runs so that the mean NEES is 6 there. The contact gates (min_force) are kept
# above the bench's tuned ones (kf 6 N: 0.65 false contacts/min on held-out runs).
estimators:
  - name: kf                    # Wahrburg et al.: Kalman filter on x = [p; f]
    type: kalman
    <<: &arm7_model
      urdf: package:robots/arm7.urdf
      tcp_frame: tcp
      armature: [0.3, 0.3, 0.2, 0.2, 0.1, 0.1, 0.05]        # kg·m², reflected rotor inertia
      friction:                                            # eq. 15, per joint
        c_C: [2.0, 2.0, 1.3, 1.3, 0.7, 0.5, 0.35]          # N·m
        c_S: [0.8, 0.8, 0.52, 0.52, 0.28, 0.2, 0.14]       # N·m
        v_S: [0.02, 0.02, 0.025, 0.025, 0.03, 0.03, 0.03]  # rad/s
        c_V: [3.0, 3.0, 2.0, 2.0, 1.0, 0.7, 0.5]           # N·m·s/rad
      Q_qdot: [1.30784e-05, 1.25449e-05, 2.32824e-05, 2.24907e-05, 2.86636e-06, 2.71709e-06, 3.06916e-06]
      Q_p_standstill: [1.07516, 3.14825, 0.739239, 0.987878, 0.26449, 0.120267, 0.0501785]
      Q_p_moving: [0.157044, 1.2679, 0.0733029, 0.330147, 0.0148621, 0.0106036, 0.00651852]
      beta: [0.0143811, 0.00479369, 0.0191748, 0.00958738, 0.00479369, 0.00575243, 0.00575243]
      noise_sample_period_s: 0.001
      Q_p_correlation_standstill_s: [0.047321, 0.0398167, 0.067312, 0.0275286, 0.0486387, 0.0418074, 0.0344749]  # s
    Q_f: [31.62, 31.62, 31.62, 1.0, 1.0, 1.0]            # N²/s, (N·m)²/s
    wrench_time_constant_s: 0.3162                       # s, Gauss–Markov wrench (tuned against the random walk)
    covariance_scale: 1.853                              # κ: mean NEES of the own Σ on the tuning runs / 6
    contact: {threshold: 0.9973, force_level: 5.0, min_force: 10.0, release_force: 5.0}  # P_C = P(F_C > 5 N)
  - name: gmo                   # baseline: momentum observer, f = (Jᵀ)⁺ r
    type: gmo
    <<: *arm7_model
    K_O: 31.62                  # 1/s
    covariance_scale: 18.92     # κ
    contact: {threshold: 0.9973, force_level: 6.0, min_force: 12.0, release_force: 6.0}
  - name: gmo_weighted          # baseline: momentum observer, weighted pseudo-inverse (eq. 17)
    type: gmo_weighted
    <<: *arm7_model
    K_O: 31.62
    covariance_scale: 26.93
    contact: {threshold: 0.9973, force_level: 6.0, min_force: 12.0, release_force: 6.0}

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7450"]   # loopback only; see config/zenoh-remote.json5 for TLS
  # not 7447: a Zenoh router or rmw_zenohd owns it on this host; by default the daemon connects
  # to one there when it runs (connect: [] turns that off; docs/service.md, fleets)
  multicast_scouting: false

publish:
  encoding: binary              # joints/wrench/contact: gatewayd.<stream>.v1 (docs/topics.md)
  health_rate_hz: 5

# What `gatewayd sim` and `gatewayd demo` emulate for this config.
sim:
  plant: arm7                   # Pinocchio model of config/robots/arm7.urdf, 1 kHz
  sync: produce                 # the emulator is the SYNC producer
  heartbeat_ms: 100
  seed: 1
  scenario: default             # external wrench profile at the TCP (steps, ramps, sines, free)
