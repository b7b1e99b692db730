# Sourced by the scripts that run StereoSGBM (protocol.sh, benchmark.sh, real_nir_data.sh): sets $venv to a
# small virtual environment with OpenCV and numpy, cached beside libtorch, and makes it once.
venv="${XSTEREO_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/xstereo}/sgbm-venv"
if [[ ! -x "$venv/bin/python" ]] || ! "$venv/bin/python" -c 'import cv2' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet opencv-python-headless numpy
fi
