#!/usr/bin/env bash
# Here (not on the device): fetch what a device call carries, into the two ignored folders
#   .whl/  cp312 wheels of the packages the device image may lack (mujoco pinned as in
#          pyproject.toml; MJX's test meshes, 6.5 MB of its 7.3 MB wheel, stripped so that wheels + repository stay
#          under the 64 MiB a call may carry), and imageio-ffmpeg's wheel (0.7.0) without its 80 MB ffmpeg,
#          which travels xz-compressed (21 MB) in a folder of its own (below);
#   .gl/   the libEGL/libglvnd debs of the device README (headless MuJoCo rendering);
#   .ffmpeg/ffmpeg.xz  imageio-ffmpeg's binary (gpu_env.sh unpacks it: the image has no ffmpeg).
#          Only calls that write videos (dataset builds, eval --videos) carry it: with the
#          shipped checkpoints (30 MB) the three folders together pass the 64 MiB a call carries.
# scripts/gpu_env.sh (on the device) installs only the wheels the image does not already provide.
# Usage: bash scripts/gpu_wheels.sh     then carry [".whl", ".gl"] in each device call
#        (and ".ffmpeg" where the call writes videos).
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
grep -qx '/.gl/' .git/info/exclude 2>/dev/null || echo /.gl/ >> .git/info/exclude
rm -rf .whl .ffmpeg && mkdir -p .whl .gl .ffmpeg
plat="--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
      --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64
      --platform manylinux1_x86_64 --platform any"
# No tensorstore (22 MB; orbax needs it): it would not fit beside the repository, and the image
# has had it; gpu_env.sh stops with the list of what is missing if not. The package list and
# its versions: scripts/gpu_wheels_needed.py (from pyproject.toml).
python3 -m pip download -q --no-deps $plat -d .whl $(python3 scripts/gpu_wheels_needed.py --download-specs)
python3 - .whl/mujoco_mjx-*.whl .whl/imageio_ffmpeg-*.whl <<'PY'
import lzma, os, sys, zipfile
# Drop MJX's test data, and imageio-ffmpeg's binary (kept apart, xz-compressed).
for wheel, dropped, kept_as in ((sys.argv[1], "mujoco/mjx/test_data/", None),
                                (sys.argv[2], "imageio_ffmpeg/binaries/ffmpeg-", ".ffmpeg/ffmpeg.xz")):
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(wheel + ".tmp", "w", zipfile.ZIP_DEFLATED) as out:
        for item in src.infolist():
            data = src.read(item)
            if item.filename.startswith(dropped):
                if kept_as:
                    with lzma.open(kept_as, "wb", preset=9) as binary:
                        binary.write(data)
                continue
            if item.filename.endswith(".dist-info/RECORD"):
                data = b"".join(line for line in data.splitlines(True) if not line.startswith(dropped.encode()))
            out.writestr(item, data)
    os.replace(wheel + ".tmp", wheel)
PY
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial && apt-get $o update > /dev/null
(cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2 2> /dev/null)
du -sh .whl .gl .ffmpeg
