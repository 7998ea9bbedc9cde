"""Build of the compiled hot-path code; everything else is declared in pyproject.toml.

- ``gatewayd.estimators._momentum``: the estimator kernels (reference: the numpy code in
  ``gatewayd.estimators.kalman``);
- ``gatewayd._canio``: the udp_multicast drain and burst send (references:
  ``gatewayd.canio.unpack_datagram``, ``pack_datagram``);
- ``gatewayd._codec``: the binary wrench, contact and joints encoders (reference: the codecs'
  ``binary_reference`` in ``gatewayd.codec``);
- ``gatewayd._state``: a signal group's per-cycle freshness summary (reference:
  ``SignalGroup.summary_reference``);
- ``gatewayd.drivers.cia402._update``: the CiA 402 driver's cycle update (reference:
  ``Cia402Driver.update_reference``; ``-ffp-contract=off`` keeps its products and sums rounded
  one by one, as numpy's are).

``optional=True``: where an extension cannot be compiled (no C compiler), the package still
installs and runs the Python reference code.
"""
from setuptools import Extension, setup

setup(ext_modules=[Extension("gatewayd.estimators._momentum", ["estimators/_momentum.c"], optional=True,
                             extra_compile_args=["-O2"]),
                   Extension("gatewayd._canio", ["gatewayd/_canio.c"], optional=True,
                             extra_compile_args=["-O2"]),
                   Extension("gatewayd._codec", ["gatewayd/_codec.c"], optional=True,
                             extra_compile_args=["-O2"]),
                   Extension("gatewayd.drivers.cia402._update", ["drivers/cia402/_update.c"],
                             include_dirs=["gatewayd"], depends=["gatewayd/_vector.h"], optional=True,
                             extra_compile_args=["-O2", "-ffp-contract=off"]),
                   Extension("gatewayd._state", ["gatewayd/_state.c"], include_dirs=["gatewayd"],
                             depends=["gatewayd/_vector.h"], optional=True,
                             extra_compile_args=["-O2"])])
