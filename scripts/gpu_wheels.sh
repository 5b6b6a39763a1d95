#!/usr/bin/env bash
# Here (not on the device): fetch what a device call carries, into the two ignored folders
#   .whl/  cp312 wheels of the packages the device image may lack (mujoco pinned as in
#          pyproject.toml; MJX's test meshes, 6.5 MB of its 7.3 MB wheel, stripped so that wheels + repository stay
#          under the 64 MiB a call may carry);
#   .gl/   the libEGL/libglvnd debs of the device README (headless MuJoCo rendering).
# scripts/gpu_env.sh (on the device) installs only the wheels the image does not already provide.
# Usage: bash scripts/gpu_wheels.sh     then carry [".whl", ".gl"] in each device call.
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
grep -qx '/.gl/' .git/info/exclude 2>/dev/null || echo /.gl/ >> .git/info/exclude
rm -rf .whl && mkdir -p .whl .gl
plat="--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
      --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64
      --platform manylinux1_x86_64 --platform any"
# No tensorstore (22 MB; orbax needs it): it would not fit beside the repository, and the image
# has had it; gpu_env.sh stops with the list of what is missing if not.
python3 -m pip download -q --no-deps $plat -d .whl \
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 pyopengl glfw trimesh etils absl-py \
  flax optax orbax-checkpoint brax jaxopt ml-collections msgpack treescope humanize simplejson \
  aiofiles prometheus-client tensorboardx imageio matplotlib kiwisolver contourpy cycler pyparsing python-dateutil
tmp=$(mktemp -d); mjx=$(ls .whl/mujoco_mjx-*.whl)
(cd "$tmp" && python3 -m zipfile -e "$OLDPWD/$mjx" . && rm -rf mujoco/mjx/test_data \
  && sed -i '/mujoco\/mjx\/test_data/d' mujoco_mjx-*.dist-info/RECORD)
rm "$mjx" && python3 - "$tmp" "$mjx" <<'PY'
import os, sys, zipfile
root, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            z.write(p, os.path.relpath(p, root))
PY
rm -rf "$tmp"
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial && apt-get $o update > /dev/null
(cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2 2> /dev/null)
du -sh .whl .gl
