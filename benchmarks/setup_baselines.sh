#!/usr/bin/env bash
# Install what benchmarks/baselines/ needs (idempotent).
#   bash benchmarks/setup_baselines.sh [PYTHON_OR_VENV]
# $1 may be a venv directory (its bin/python is used) or a python executable;
# default: the current `python3`.
#  - apt: libsundials-dev (Debian bookworm ships SUNDIALS 6.4), build tools
#  - pip: numpy, scipy, mujoco, and scikits-odes 2.7.0 built from source against
#    the system SUNDIALS (6.4 here; scikits-odes 3.x was not tried: it expects a
#    newer SUNDIALS than Debian bookworm ships).
set -euo pipefail

PY=${1:-python3}
if [ -d "$PY" ]; then PY="$PY/bin/python"; fi
"$PY" -c 'import sys; assert sys.version_info >= (3, 10)' 

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

need_apt=0
dpkg -s libsundials-dev >/dev/null 2>&1 || need_apt=1
command -v gcc >/dev/null 2>&1 || need_apt=1
if [ "$need_apt" -eq 1 ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
    libsundials-dev build-essential pkg-config
fi

"$PY" -m pip install -q "numpy>=1.26" "scipy>=1.11" "mujoco>=3.3"

if ! "$PY" -c 'from scikits.odes import ode' >/dev/null 2>&1; then
  # Builds from the sdist against /usr/include/sundials (about 1-2 minutes). It cannot build on
  # Python >= 3.12 (its setup needs numpy.distutils, gone with NumPy 2 / Python 3.12), and
  # scikits-odes 3.x needs a newer SUNDIALS than Debian bookworm's 6.4: there the CVODE
  # baselines are recorded as "not installed" and the others run.
  SUNDIALS_INST=/usr "$PY" -m pip install -q "scikits-odes==2.7.0" \
    || echo "setup_baselines: scikits-odes (CVODE) could not be built for $("$PY" --version);" \
            "the CVODE baselines will be skipped" >&2
fi

"$PY" - <<'PY'
import mujoco, scipy, numpy
try:
    from scikits.odes import ode
except ImportError:
    cvode = "CVODE not available"
else:
    def f(t, y, yd):
        yd[0] = -y[0]
    r = ode("cvode", f, old_api=False, rtol=1e-8, atol=1e-10).solve([0.0, 1.0], [1.0])
    assert r.flag == 0 and abs(r.values.y[-1, 0] - 0.36787944117144233) < 1e-6, r
    cvode = "scikits.odes CVODE OK"
print(f"baselines ready: numpy {numpy.__version__}, scipy {scipy.__version__}, "
      f"mujoco {mujoco.__version__}, {cvode}")
PY
