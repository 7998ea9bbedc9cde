"""Modbus RTU pressure transmitters on a serial line (the ``serial_pressure`` driver).

One room per protocol, the same file names in each: ``params`` (config model), ``frames``
(wire format: pure encode/decode shared by driver and emulator), ``driver`` (the plugin),
``emulator`` (the simulated device), ``setup`` (start-up, where there is one).
"""

from .driver import SerialPressureDriver

__all__ = ["SerialPressureDriver"]
