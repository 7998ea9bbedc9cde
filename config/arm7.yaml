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

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]   # loopback only; see config/zenoh-remote.json5 for TLS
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
