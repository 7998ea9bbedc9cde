# The example load cell on a CAN bus, with its wrench estimator (docs/plugins.md).
robot: gripper
buses:
  can0: {interface: socketcan, channel: can0, bitrate: 1000000}
cycle:
  rate_hz: 1000
sources:
  - name: cell
    driver: loadcell            # entry point of gatewayd-loadcell
    bus: can0
    node_id: 5
    counts_per_newton: 1000     # 1 count = 1 mN
estimators:
  - name: grip
    type: loadcell_wrench
    cell: cell
    axis: [0, 0, 1]
    sigma_n: 0.05
    force_level: 1.0
