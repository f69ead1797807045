# Source me: the suite's environment (venv or /opt/ros/jazzy, the colcon install, DDS on
# loopback). ROS_DOMAIN_ID defaults to 42 here; tests pick their own.
_bitnaza_top=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
if [ -f /opt/ros/jazzy/setup.bash ]; then source /opt/ros/jazzy/setup.bash; fi
source "$_bitnaza_top/.venv/bin/activate"
if [ -f "$_bitnaza_top/install/setup.bash" ]; then
  # colcon's setup.bash picks the python it was built with; keep the venv first on PATH.
  COLCON_PYTHON_EXECUTABLE="$_bitnaza_top/.venv/bin/python" source "$_bitnaza_top/install/setup.bash"
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
unset _bitnaza_top
