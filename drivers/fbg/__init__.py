"""What the FBG interrogator protocols share: TCP driver base, peak assignment, frames, emulators.

One room per protocol, the same file names in each: ``params`` (config model), ``frames``
(wire format: pure encode/decode shared by driver and emulator), ``driver`` (the plugin),
``emulator`` (the simulated device), ``setup`` (start-up, where there is one).
"""
