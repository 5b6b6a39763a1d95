"""Print the carried wheels (``.whl/``) that this host needs: the pinned MuJoCo ones always, any
other only where the host's Python cannot import it at the version the project needs. Exit 1,
naming them, where a package the project imports is neither on the host nor carried.

    python3 scripts/gpu_wheels_needed.py .whl      (scripts/gpu_env.sh calls it on the device)
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata as metadata
import sys
from pathlib import Path

PINNED = ("mujoco", "mujoco_core", "mujoco_mjx")
# wheel name -> (import name, lowest version the project needs, or None for any)
MODULES = {
    "flax": ("flax", "0.12.8"), "optax": ("optax", "0.2.9"), "orbax_checkpoint": ("orbax.checkpoint", "0.12.13"),
    "brax": ("brax", "0.14.2"), "pyopengl": ("OpenGL", None), "glfw": ("glfw", None), "trimesh": ("trimesh", None),
    "etils": ("etils", None), "absl_py": ("absl", None), "jaxopt": ("jaxopt", None), "ml_collections": ("ml_collections", None),
    "msgpack": ("msgpack", None), "treescope": ("treescope", None), "humanize": ("humanize", None),
    "simplejson": ("simplejson", None), "aiofiles": ("aiofiles", None), "prometheus_client": ("prometheus_client", None),
    "tensorboardx": ("tensorboardX", None), "imageio": ("imageio", None), "matplotlib": ("matplotlib", None),
    "kiwisolver": ("kiwisolver", None), "contourpy": ("contourpy", None), "cycler": ("cycler", None),
    "pyparsing": ("pyparsing", None), "python_dateutil": ("dateutil", None),
}
# Imported by the project or its carried packages, never carried (too big): must be on the host.
HOST_ONLY = ("jax", "numpy", "scipy", "tensorstore", "PIL", "yaml")


def version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split(".")[:3] if part.isdigit())


def host_has(module: str, wheel: str, lowest: str | None) -> bool:
    try:
        with contextlib.redirect_stdout(sys.stderr):  # some packages print on import; stdout is the list
            importlib.import_module(module)
    except Exception:
        return False
    if lowest is None:
        return True
    try:
        return version_tuple(metadata.version(wheel.replace("_", "-"))) >= version_tuple(lowest)
    except metadata.PackageNotFoundError:
        return False


def main(folder: str) -> int:
    needed, missing = [], []
    for wheel in sorted(Path(folder).glob("*.whl")):
        name = wheel.name.split("-")[0].lower()
        if name in PINNED or (name in MODULES and not host_has(*MODULES[name][:1], name, MODULES[name][1])):
            needed.append(str(wheel))
    for module in HOST_ONLY:
        try:
            with contextlib.redirect_stdout(sys.stderr):
                importlib.import_module(module)
        except Exception:
            missing.append(module)
    if missing:
        print(f"this host lacks {', '.join(missing)}, which are not carried (see scripts/gpu_wheels.sh)", file=sys.stderr)
        return 1
    print(" ".join(needed))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else ".whl"))
