"""Build of the compiled estimator kernels; everything else is declared in pyproject.toml.

``optional=True``: where the extension cannot be compiled (no C compiler), the package still
installs and the estimators run their numpy reference code (``gatewayd.estimators.kalman``).
"""
from setuptools import Extension, setup

setup(ext_modules=[Extension("gatewayd.estimators._momentum", ["estimators/_momentum.c"], optional=True,
                             extra_compile_args=["-O2"])])
