# Source me: the one place the project's environment is set (venv, overlay, DDS range/domain).
# Used by the Makefile, the tests and CI.  Usage: source scripts/env.sh
_STR_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
source "$_STR_ROOT/.venv/bin/activate"
export AMENT_PREFIX_PATH="$_STR_ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# local_setup.bash reads unset variables; relax nounset while sourcing it
case $- in *u*) _str_u=1; set +u;; *) _str_u=0;; esac
# shellcheck disable=SC1091
source "$_STR_ROOT/install/local_setup.bash"
[ "$_str_u" = 1 ] && set -u
unset _str_u
# DDS stays on loopback unless the user widens it deliberately (docs/networking.md)
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# With LOCALHOST, a Fast DDS profile binds the participants' receive sockets to 127.0.0.1
# (docs/hardening.md).  Fast DDS 2.14 (Jazzy) reads FASTRTPS_DEFAULT_PROFILES_FILE; the
# FASTDDS_ name is the one of Fast DDS 3.  Widening the range drops the profile.
_STR_DDS_PROFILE="$_STR_ROOT/src/str_driver/config/fastdds_localhost.xml"
if [ "$ROS_AUTOMATIC_DISCOVERY_RANGE" = LOCALHOST ]; then
  export FASTRTPS_DEFAULT_PROFILES_FILE="$_STR_DDS_PROFILE"
  export FASTDDS_DEFAULT_PROFILES_FILE="$_STR_DDS_PROFILE"
else
  [ "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" = "$_STR_DDS_PROFILE" ] && unset FASTRTPS_DEFAULT_PROFILES_FILE
  [ "${FASTDDS_DEFAULT_PROFILES_FILE:-}" = "$_STR_DDS_PROFILE" ] && unset FASTDDS_DEFAULT_PROFILES_FILE
fi
unset _STR_DDS_PROFILE
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
# One BLAS thread per process unless the user chose otherwise (docs/scale.md): the
# matrices are small, and with the default of one thread per core a BLAS call under load
# from other processes waits for busy cores; the thread count is fixed when numpy is
# imported (no node parameter can set it).
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
export MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export STR_ROOT="$_STR_ROOT"
