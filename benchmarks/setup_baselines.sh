#!/usr/bin/env bash
# Install what benchmarks/baselines/ needs (idempotent).
#   bash benchmarks/setup_baselines.sh [PYTHON_OR_VENV]
# $1 may be a venv directory (its bin/python is used) or a python executable;
# default: the current `python3`.
#  - pip: numpy, scipy, mujoco, and scikit-sundae 1.2.0 (import name `sksundae`), the
#    SUNDIALS CVODE binding: binary wheels that bundle SUNDIALS (7.9), so no system
#    SUNDIALS, compiler or apt packages are needed (Python 3.11-3.15).
set -euo pipefail

PY=${1:-python3}
if [ -d "$PY" ]; then PY="$PY/bin/python"; fi
"$PY" -c 'import sys; assert sys.version_info >= (3, 10)'

"$PY" -m pip install -q "numpy>=1.26" "scipy>=1.11" "mujoco>=3.3"

if ! "$PY" -c 'import sksundae.cvode' >/dev/null 2>&1; then
  # A wheel, no build step. Where none exists for this Python/platform the CVODE
  # baselines are recorded as "not installed" and the others run.
  "$PY" -m pip install -q --only-binary=:all: "scikit-sundae==1.2.0" \
    || echo "setup_baselines: scikit-sundae (CVODE) could not be installed for $("$PY" --version);" \
            "the CVODE baselines will be skipped" >&2
fi

"$PY" - <<'PY'
import math

import mujoco, scipy, numpy
try:
    import sksundae
    from sksundae.cvode import CVODE
except ImportError:
    cvode = "CVODE not available"
else:
    def f(t, y, yp):
        yp[0] = -y[0]
    r = CVODE(f, rtol=1e-8, atol=1e-10).solve([0.0, 0.5, 1.0], [1.0])
    assert r.success and abs(r.y[-1, 0] - math.exp(-1.0)) < 1e-6, r
    cvode = f"scikit-sundae {sksundae.__version__} CVODE OK"
print(f"baselines ready: numpy {numpy.__version__}, scipy {scipy.__version__}, "
      f"mujoco {mujoco.__version__}, {cvode}")
PY
