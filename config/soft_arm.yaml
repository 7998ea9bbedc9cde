# soft_arm — the bionic soft arm of Pilch et al.: 3 pneumatic rotary drives + 4 bellows
# segments (q ∈ R⁷), 18 chamber pressures and 7 joint angles from DBC-described CAN sensor nodes
# at 200 Hz (config/soft_arm.dbc, docs/drivers.md). Estimator: probabilistic quasi-static TCP force.
robot: soft_arm
description: bionic soft arm, DBC sensor nodes on can1, quasi-static TCP force with P_C

buses:
  can1:
    interface: socketcan        # real robot: SocketCAN can1 at 1 Mbit/s
    channel: can1
    bitrate: 1000000

cycle:
  rate_hz: 200                  # the sensor nodes' message rate (GenMsgCycleTime 5 ms)
  deadline_ms: 4.0              # fire an incomplete cycle 4 ms after it opened
  idle_rate_hz: 10

sources:
  - name: sensors
    driver: dbc
    bus: can1
    dbc: package:soft_arm.dbc
    max_age_ms: 25              # 5 message periods
    velocity: none              # the estimator differentiates the angles itself
    pressures:                  # chamber pressures, converted to Pa from the DBC units
      - {name: rot1_a, message: ROT1_STATE, signal: ROT1_PressureA}
      - {name: rot1_b, message: ROT1_STATE, signal: ROT1_PressureB}
      - {name: rot2_a, message: ROT2_STATE, signal: ROT2_PressureA}
      - {name: rot2_b, message: ROT2_STATE, signal: ROT2_PressureB}
      - {name: rot3_a, message: ROT3_STATE, signal: ROT3_PressureA}
      - {name: rot3_b, message: ROT3_STATE, signal: ROT3_PressureB}
      - {name: seg1_a, message: SEG1_PRESSURES, signal: SEG1_Pressure1}
      - {name: seg1_b, message: SEG1_PRESSURES, signal: SEG1_Pressure2}
      - {name: seg1_c, message: SEG1_PRESSURES, signal: SEG1_Pressure3}
      - {name: seg2_a, message: SEG2_PRESSURES, signal: SEG2_Pressure1}
      - {name: seg2_b, message: SEG2_PRESSURES, signal: SEG2_Pressure2}
      - {name: seg2_c, message: SEG2_PRESSURES, signal: SEG2_Pressure3}
      - {name: seg3_a, message: SEG3_PRESSURES, signal: SEG3_Pressure1}
      - {name: seg3_b, message: SEG3_PRESSURES, signal: SEG3_Pressure2}
      - {name: seg3_c, message: SEG3_PRESSURES, signal: SEG3_Pressure3}
      - {name: seg4_a, message: SEG4_PRESSURES, signal: SEG4_Pressure1}
      - {name: seg4_b, message: SEG4_PRESSURES, signal: SEG4_Pressure2}
      - {name: seg4_c, message: SEG4_PRESSURES, signal: SEG4_Pressure3}
    joints:                     # q = [rot1 rot2 rot3 | seg1 seg2 seg3 seg4], rad
      - {name: rot1, message: ROT1_STATE, signal: ROT1_Angle}
      - {name: rot2, message: ROT2_STATE, signal: ROT2_Angle}
      - {name: rot3, message: ROT3_STATE, signal: ROT3_Angle}
      - {name: seg1, message: SEG1_ANGLE, signal: SEG1_BendAngle}
      - {name: seg2, message: SEG2_ANGLE, signal: SEG2_BendAngle}
      - {name: seg3, message: SEG3_ANGLE, signal: SEG3_BendAngle}
      - {name: seg4, message: SEG4_ANGLE, signal: SEG4_BendAngle}

estimators:
  - name: quasi_static          # Pilch et al. eqs. 2-18 (docs/estimators.md)
    type: quasi_static
    ctrl_direction: [0, 0, -1]  # P_C,ctrl for a push along z^T of the tool (eq. 16-18)

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7450"]
  multicast_scouting: false

publish:
  encoding: binary
  health_rate_hz: 5

sim:
  plant: soft_arm               # quasi-static plant: slow motions, thread pulls, pushes along z^T
  rate_hz: 200
  seed: 3
  scenario: contacts
