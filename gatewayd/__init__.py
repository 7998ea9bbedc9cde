"""gatewayd: hardware gateway daemon for force-sensitive robots."""
import os as _os

__version__ = "0.1.0"

# The estimators multiply matrices of 7..13 rows every millisecond: a multi-threaded BLAS only
# adds wake-ups and spinning worker threads that steal the cores the receive and cycle threads
# need. One BLAS thread unless the user asked otherwise (must happen before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
