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
# in base axes. The model (links, armature, friction) and the noise come from `gatewayd calibrate` on
# free-motion data (here: from
# bench/kalman_vs_gmo.py's calibration runs of the simulated arm, config/arm7_estimators.generated.yaml);
# Q_f and K_O are the tuning knobs; covariance_scale κ (the published covariance is κ·Σ) is calibrated
# on the bench's κ runs so that the mean NEES is 6 there. The contact gates (min_force) are kept
# above the bench's tuned ones (kf 6 N: 0.65 false contacts/min on held-out runs).
estimators:
  - name: kf                    # Wahrburg et al.: Kalman filter on x = [p; f]
    type: kalman
    <<: &arm7_model
      urdf: package:robots/arm7.urdf
      tcp_frame: tcp
      armature: [0.291073, 0.304911, 0.183962, 0.186268, 0.0983278, 0.102792, 0.0490257]        # kg·m², reflected rotor inertia (identified)
      inertial:                                            # identified links: [m, m·c, I] per joint frame
        joint1: [3.89539, -1.56581e-19, -0.0949853, 0.394408, 0.0603163, 2.39069e-05, 0.0579305, -0.000250309, 0.010426, 0.0119264]
        joint2: [4.0044, 0.01174, 0.196603, 0.380782, 0.0643707, -0.000541649, 0.0547049, -0.00054853, -0.019875, 0.0197224]
        joint3: [3.19403, -0.0082314, 0.0593162, 0.192427, 0.0297895, 0.000275375, 0.0284853, -0.000596002, -0.00229612, 0.0105234]
        joint4: [3.75387, -0.000728111, -0.0816341, 0.325358, 0.0530235, -0.00215385, 0.0465299, -0.00297471, 0.00213098, 0.014816]
        joint5: [2.45572, 0.000188137, -0.042931, 0.297269, 0.0501026, -0.000274757, 0.0488425, 0.000748008, 0.0076022, 0.00633172]
        joint6: [1.65338, 0.000262594, 0.0148819, 0.0713498, 0.00545781, -6.27909e-05, 0.00539733, -5.79802e-05, -0.000645226, 0.00284493]
        joint7: [1.13184, -0.000240245, 0.000204317, 0.0753792, 0.00699806, 2.00261e-05, 0.00726372, 0.000159228, -0.000175985, 0.00123936]
      friction:                                            # eq. 15, per joint (identified)
        c_C: [1.91513, 1.97762, 1.33778, 1.23715, 0.722008, 0.512798, 0.364338]          # N·m
        c_S: [0.897684, 0.845099, 0.754406, 0.48163, 0.279658, 0.199494, 0.137812]       # N·m
        v_S: [0.02, 0.02, 0.025, 0.025, 0.03, 0.03, 0.03]  # rad/s
        c_V: [3.1343, 3.20752, 2.22514, 1.84359, 0.962143, 0.646002, 0.478801]           # N·m·s/rad
      Q_qdot: [1.30784e-05, 1.25449e-05, 2.32824e-05, 2.24907e-05, 2.86636e-06, 2.71709e-06, 3.06916e-06]
      Q_p_standstill: [1.07215, 1.4879, 0.741974, 0.665534, 0.266669, 0.120618, 0.0508282]
      Q_p_moving: [0.152991, 0.150755, 0.0598089, 0.0606151, 0.0144543, 0.00998196, 0.00645889]
      beta: [0.0143811, 0.0143811, 0.0191748, 0.015979, 0.00479369, 0.00575243, 0.00575243]
      noise_sample_period_s: 0.001
      Q_p_correlation_standstill_s: [0.0469925, 0.0557998, 0.0634243, 0.0623607, 0.047335, 0.0405551, 0.0333211]  # s
    Q_f: [100, 100, 100, 1, 1, 1]            # N²/s, (N·m)²/s
    wrench_time_constant_s: 0.3162                       # s, Gauss–Markov wrench (tuned against the random walk)
    covariance_scale: 0.595                              # κ: mean NEES of the own Σ on the κ runs / 6
    contact: {threshold: 0.9973, force_level: 5.0, min_force: 10.0, release_force: 5.0}  # P_C = P(F_C > 5 N)
  - name: gmo                   # baseline: momentum observer, f = (Jᵀ)⁺ r
    type: gmo
    <<: *arm7_model
    K_O: 31.62                  # 1/s
    covariance_scale: 35.54     # κ
    contact: {threshold: 0.9973, force_level: 6.0, min_force: 12.0, release_force: 6.0}
  - name: gmo_weighted          # baseline: momentum observer, weighted pseudo-inverse (eq. 17)
    type: gmo_weighted
    <<: *arm7_model
    K_O: 31.62
    covariance_scale: 41.26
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
