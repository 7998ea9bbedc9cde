"""The compiled kernels' one switch (plugin API).

Every hot-path module that has a C extension (``gatewayd/_canio.c``, ``_codec.c``, ``_state.c``,
``estimators/_momentum.c``, ``drivers/cia402/_update.c``) keeps its Python / numpy reference and
falls back to it when the extension is not built. ``GATEWAYD_PURE_PYTHON`` set to anything but
"" or "0" when the process starts makes every one of them take the reference instead
(:data:`PURE_PYTHON`), so the whole daemon can be run and tested without compiled code.
``gatewayd/codec.py`` reads the variable itself: it must also load as a file of its own.
"""
from __future__ import annotations

import os

#: True when GATEWAYD_PURE_PYTHON asks for the Python references everywhere
PURE_PYTHON: bool = os.environ.get("GATEWAYD_PURE_PYTHON", "").strip() not in ("", "0")
