"""CANopen CiA 402 motor drives (Maxon EPOS4, Elmo, generic).

One room per protocol, the same file names in each: ``params`` (config model), ``frames``
(wire format: pure encode/decode shared by driver and emulator), ``driver`` (the plugin),
``emulator`` (the simulated device), ``setup`` (start-up, where there is one).
"""

from .driver import Cia402Driver
from .params import Cia402Params, NodeParams, TpdoParams

__all__ = ["Cia402Driver", "Cia402Params", "NodeParams", "TpdoParams"]
