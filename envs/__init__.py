"""MJX environments: the Panda tasks of the paper and a toy env with a known safe set.

``make(name, **overrides)`` builds a task from its ``default_config()`` with fields replaced;
unknown names raise an error listing the registered ones.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

# name -> (module, class); modules import lazily so `import mjx_hj.envs` stays cheap.
TASKS: dict[str, tuple[str, str]] = {
    "safe_grab": ("mjx_hj.envs.safe_grab", "SafeGrab"),
    "safe_wipe": ("mjx_hj.envs.safe_wipe", "SafeWipe"),
    "stack_blocks_3": ("mjx_hj.envs.stack_blocks", "StackBlocks3"),
    "stack_blocks_4": ("mjx_hj.envs.stack_blocks", "StackBlocks4"),
    "toy": ("mjx_hj.envs.toy", "DriftingBoat"),
    "drifting_boat": ("mjx_hj.envs.toy", "DriftingBoat"),  # the evaluator's name for the toy env
}
# Other names of a registered env -> its canonical name (one place for the toy env's two names).
ALIASES: dict[str, str] = {"toy": "drifting_boat"}
TASK_NAMES: tuple[str, ...] = tuple(n for n in TASKS if n not in ("toy", "drifting_boat"))


def canonical_name(name: str) -> str:
    """The registry's canonical name of ``name`` (``toy`` -> ``drifting_boat``); raises for unknown names."""
    _lookup(name)
    return ALIASES.get(name, name)


def default_config(name: str) -> Any:
    module, _ = _lookup(name)
    return importlib.import_module(module).default_config()


def make(name: str, **overrides: Any):
    """Build the env registered as ``name``; ``overrides`` replace config fields."""
    module, cls = _lookup(name)
    mod = importlib.import_module(module)
    config = mod.default_config() if not hasattr(mod, f"default_config_{name}") else getattr(mod, f"default_config_{name}")()
    if overrides:
        fields = {f.name for f in dataclasses.fields(config)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown config field(s) {bad} for {name!r}; accepted: {sorted(fields)}")
        config = dataclasses.replace(config, **overrides)
    return getattr(mod, cls)(config)


def _lookup(name: str) -> tuple[str, str]:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; accepted tasks: {sorted(TASKS)}")
    return TASKS[name]
