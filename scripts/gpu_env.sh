# Source on a GPU host that has no package registry: unpack the carried GL debs (.gl/), install
# the carried wheels (.whl/, made by scripts/gpu_wheels.sh) that the image lacks (mujoco always:
# it is pinned) and point Python at them. Usage: source scripts/gpu_env.sh
for f in .gl/*.deb; do [ -e "$f" ] && dpkg -x "$f" /; done; ldconfig
wheels=$(python3 scripts/gpu_wheels_needed.py .whl) || return 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $wheels >/tmp/pip_gpu.log 2>&1 || { cat /tmp/pip_gpu.log; return 1; }
export PYTHONPATH=/tmp/site:$PWD/.gpu_src${PYTHONPATH:+:$PYTHONPATH}
# The project itself, importable as mjx_hj (envs/ train/ eval/ mapped as in pyproject.toml).
mkdir -p .gpu_src/mjx_hj
cp -r mjx_hj/* .gpu_src/mjx_hj/
for room in envs train eval; do rm -rf .gpu_src/mjx_hj/$room; cp -r $room .gpu_src/mjx_hj/$room; done
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
# imageio-ffmpeg's binary, carried apart from its wheel by calls that write videos (scripts/gpu_wheels.sh)
if [ -f .ffmpeg/ffmpeg.xz ]; then
  python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open('.ffmpeg/ffmpeg.xz'), open('/tmp/ffmpeg', 'wb'))" \
    && chmod +x /tmp/ffmpeg && export IMAGEIO_FFMPEG_EXE=/tmp/ffmpeg
fi
mjxhj() { python3 -P -c "import sys; from mjx_hj.cli import main; sys.exit(main(sys.argv[1:]))" "$@"; }
# Shipped weights (GT filters, the encoder and its precomputed text states) beside the copy.
ln -sfn "$PWD/checkpoints" .gpu_src/checkpoints
