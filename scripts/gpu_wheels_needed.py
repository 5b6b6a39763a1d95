"""The carried wheels of a device call, in one place: ``--download-specs`` prints what
scripts/gpu_wheels.sh fetches; given a folder it prints the wheels there that this host needs
(the pinned MuJoCo ones always, any other only where the host's Python cannot import it at the
version pyproject.toml asks for). Exit 1, naming them, where a package the project imports is
neither on the host nor carried. Versions come from pyproject.toml.

    python3 scripts/gpu_wheels_needed.py --download-specs   (scripts/gpu_wheels.sh, here)
    python3 scripts/gpu_wheels_needed.py .whl               (scripts/gpu_env.sh, on the device)
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata as metadata
import re
import sys
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
# Pinned in pyproject.toml and installed whatever the host has; mujoco-core is mujoco's binary
# half, at mujoco's version.
PINNED = ("mujoco", "mujoco-core", "mujoco-mjx")
# Carried where the host lacks them: pip name -> import name.
IMPORTS = {
    "flax": "flax", "optax": "optax", "orbax-checkpoint": "orbax.checkpoint", "brax": "brax",
    "pyopengl": "OpenGL", "glfw": "glfw", "trimesh": "trimesh", "etils": "etils", "absl-py": "absl",
    "jaxopt": "jaxopt", "ml-collections": "ml_collections", "msgpack": "msgpack", "treescope": "treescope",
    "humanize": "humanize", "simplejson": "simplejson", "aiofiles": "aiofiles",
    "prometheus-client": "prometheus_client", "tensorboardx": "tensorboardX", "imageio": "imageio",
    "matplotlib": "matplotlib", "kiwisolver": "kiwisolver", "contourpy": "contourpy", "cycler": "cycler",
    "pyparsing": "pyparsing", "python-dateutil": "dateutil", "imageio-ffmpeg": "imageio_ffmpeg",
}
# On the device image (KINDS.md's package list, read 2026-11-17) with no floor in pyproject.toml,
# or one years old (imageio 2.30, matplotlib 3.8): not downloaded, so that the wheels, the
# ffmpeg binary (scripts/gpu_wheels.sh) and the repository fit in the 64 MiB a call carries.
ON_THE_IMAGE = ("absl-py", "aiofiles", "etils", "humanize", "msgpack", "treescope", "simplejson",
                "prometheus-client", "imageio", "matplotlib", "kiwisolver", "contourpy", "cycler",
                "pyparsing", "python-dateutil")
# Carried at this version, within pyproject.toml's range: imageio-ffmpeg 0.7.0's ffmpeg (7.0.2)
# xz-compresses to 21 MB, 0.8's (ffmpeg 9) to 48 MB, more than the call's 64 MiB leave.
DEVICE_VERSIONS = {"imageio-ffmpeg": "0.7.0"}
# Imported by the project or its carried packages, never carried (too big): must be on the host.
HOST_ONLY = ("jax", "numpy", "scipy", "tensorstore", "PIL", "yaml",
             *(IMPORTS[name] for name in ON_THE_IMAGE))


def normalized(name: str) -> str:
    """A distribution name as wheel files and metadata compare it (PEP 503, with underscores)."""
    return re.sub(r"[-_.]+", "_", name).lower()


def project_versions() -> dict[str, tuple[str, str]]:
    """pyproject.toml's dependencies with a version: normalized name -> (``==`` or ``>=``, version)."""
    with open(PYPROJECT, "rb") as f:
        dependencies = tomllib.load(f)["project"]["dependencies"]
    found = (re.fullmatch(r"([A-Za-z0-9_.-]+)\s*(==|>=)\s*([0-9][\w.]*)", d.strip()) for d in dependencies)
    return {normalized(m[1]): (m[2], m[3]) for m in found if m}


def download_specs() -> list[str]:
    """pip requirement strings of every carried package, pinned or floored as pyproject.toml says."""
    versions = project_versions()
    versions[normalized("mujoco-core")] = versions[normalized("mujoco")]
    specs = []
    for name in (*PINNED, *(n for n in IMPORTS if n not in ON_THE_IMAGE)):
        op, version = versions.get(normalized(name), ("", ""))
        if name in DEVICE_VERSIONS:
            op, version = "==", DEVICE_VERSIONS[name]
        specs.append(f"{name}{op}{version}")
    return specs


def version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split(".")[:3] if part.isdigit())


def importable(module: str) -> bool:
    try:
        with contextlib.redirect_stdout(sys.stderr):  # some packages print on import; stdout is the list
            importlib.import_module(module)
    except Exception:
        return False
    return True


def host_has(name: str, lowest: str | None) -> bool:
    """Whether the host imports carried package ``name`` at ``lowest`` or later."""
    if not importable(IMPORTS[name]):
        return False
    if lowest is None:
        return True
    try:
        return version_tuple(metadata.version(name)) >= version_tuple(lowest)
    except metadata.PackageNotFoundError:
        return False


def needed_wheels(folder: str) -> list[str]:
    """The wheels in ``folder`` to install here: pinned ones, and those the host lacks."""
    versions = project_versions()
    pinned = {normalized(n) for n in PINNED}
    by_wheel_name = {normalized(n): n for n in IMPORTS}
    needed = []
    for wheel in sorted(Path(folder).glob("*.whl")):
        key = normalized(wheel.name.split("-")[0])
        if key in pinned:
            needed.append(str(wheel))
        elif key in by_wheel_name:
            op, version = versions.get(key, (None, None))
            if not host_has(by_wheel_name[key], version if op == ">=" else None):
                needed.append(str(wheel))
    return needed


def main(argv: list[str]) -> int:
    if argv[:1] == ["--download-specs"]:
        print(" ".join(download_specs()))
        return 0
    needed = needed_wheels(argv[0] if argv else ".whl")
    missing = [module for module in HOST_ONLY if not importable(module)]
    if missing:
        print(f"this host lacks {', '.join(missing)}, which are not carried (see scripts/gpu_wheels.sh)", file=sys.stderr)
        return 1
    print(" ".join(needed))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
