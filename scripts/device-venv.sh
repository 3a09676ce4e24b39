#!/usr/bin/env bash
# The device install path: ROS 2 from the system (its apt packages under /opt/ros/<distro>),
# the project in a venv that sees it. The PyPI ROS wheels are not used (they exist for x86_64
# only); `make venv` stays the x86 development and CI path.
#
#   source /opt/ros/<distro>/setup.bash
#   scripts/device-venv.sh [VENV] [EXTRAS] [PROFILE]      # defaults: .venv-device edge,ble
#
# Makes VENV with --system-site-packages (the distro's Python packages: numpy, yaml, ...), with
# the interpreter the distro's rclpy was built for (PYTHON, default /usr/bin/python3 when it
# exists), installs only '.[EXTRAS]', and ends with `edge-doctor --profile PROFILE`, whose exit
# status it returns (0: the profile can run).
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV=${1:-.venv-device}
EXTRAS=${2:-edge,ble}
PROFILE=${3:-$ROOT/profiles/dev-2core.toml}
if [ -z "${PYTHON:-}" ]; then
  if [ -x /usr/bin/python3 ]; then PYTHON=/usr/bin/python3; else PYTHON=python3; fi
fi

if [ -z "${ROS_DISTRO:-}" ]; then
  echo "device-venv: ROS_DISTRO is not set: run \`source /opt/ros/<distro>/setup.bash\` first" \
       "(install: sudo apt install ros-jazzy-ros-base ros-jazzy-rmw-fastrtps-cpp" \
       "ros-jazzy-control-msgs)" >&2
  exit 2
fi
if ! "$PYTHON" -c "import rclpy, control_msgs.action" 2>/dev/null; then
  echo "device-venv: $PYTHON cannot import rclpy and control_msgs after sourcing ROS 2" \
       "$ROS_DISTRO; install them: sudo apt install ros-$ROS_DISTRO-ros-base" \
       "ros-$ROS_DISTRO-control-msgs, or set PYTHON to the distro's python3" >&2
  exit 2
fi
"$PYTHON" -m venv --system-site-packages "$VENV"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check "$ROOT[$EXTRAS]"
echo "device-venv: installed '.[$EXTRAS]' in $VENV over ROS 2 $ROS_DISTRO; checking $PROFILE"
"$VENV/bin/edge-doctor" --profile "$PROFILE"
