#!/usr/bin/env bash
# Set up qdp on a fresh Debian/Ubuntu machine: system packages for headless rendering, a
# virtual environment in .venv, torch (CPU build) first, then pinned dependencies and qdp.
# Idempotent: re-running it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3

# 1. System packages: EGL (default) and OSMesa (fallback) for offscreen MuJoCo rendering,
#    ffmpeg comes with imageio-ffmpeg; libusb for pyrealsense2 (the RealSense extra).
need_apt=()
for pkg in libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libusb-1.0-0; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
  echo "setup: installing system packages: ${need_apt[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

# 2. Virtual environment.
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
"$VPY" -m pip install -q --upgrade pip >/dev/null 2>&1 || true

# 3. torch first and explicitly: an unpinned torch would pull a multi-GB CUDA build. For a
#    CPU-only wheel on a machine of your own, point PIP_EXTRA_INDEX_URL at PyTorch's CPU index.
"$VPY" -m pip install -q torch==2.13.0

# 4. Pinned dependencies, then the asset packages without their (unneeded, uninstallable)
#    dependencies, then qdp itself.
"$VPY" -m pip install -q -r requirements/lock.txt
"$VPY" -m pip install -q --no-deps furniture-bench==0.1 gymnasium-robotics==1.4.2 robosuite==1.5.2
"$VPY" -m pip install -q --no-deps -e .
#    The optional extras the tests exercise (RealSense over its software device, OpenCV for qdp calibrate);
#    QDP_NO_EXTRAS=1 skips them (their tests then skip).
if [ "${QDP_NO_EXTRAS:-0}" != "1" ]; then
  "$VPY" -m pip install -q --no-deps -r requirements/extras.txt
fi
# 5. Derived files made from the installed third-party assets (never committed): the hand geometry
#    that synthetic clouds draw, exported from the robot description into $QDP_CACHE.
"$VPY" -m qdp.sim.hand_geometry >/dev/null
"$VPY" -m qdp.sim.hand_geometry --robot kinova_gen3 >/dev/null
"$VPY" -c "import qdp.sim, mujoco, torch; print('setup: qdp ready (mujoco', mujoco.__version__, '| torch', torch.__version__ + ')')"
