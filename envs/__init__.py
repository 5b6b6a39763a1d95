"""MJX environments: the Panda tasks of the paper and a toy env with a known safe set.

``make(name, **overrides)`` builds a task from its registered config function with fields
replaced; ``default_config(name)`` is that same config, unbuilt. Unknown names raise an error
listing the registered ones. Every registered env is a
:class:`~mjx_hj.envs.base.ConstrainedEnv` (the protocol of :mod:`mjx_hj.envs.base`).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable


@dataclasses.dataclass(frozen=True)
class Task:
    """Where a registered env lives: its module, its class and its config function.

    The one lookup both :func:`make` and :func:`default_config` use, so the config an env is
    built from and the config reported for its name cannot drift apart.
    """

    module: str
    env_class: str
    config_function: str = "default_config"
    panda: bool = True  # an MJX Panda task (the paper's); False for the toy env
    # The mjx_hj.trained.OBS_MODES entry of the env's own observation: "gt" (privileged state
    # and constraint multi-hot) for the Panda tasks, "toy" for the toy env's state.
    native_obs_mode: str = "gt"

    def load(self) -> tuple[type, Callable[[], Any]]:
        """(env class, config function); the module imports only now, so the registry stays cheap."""
        module = importlib.import_module(self.module)
        return getattr(module, self.env_class), getattr(module, self.config_function)


# Canonical name -> where it lives (modules import lazily so `import mjx_hj.envs` stays cheap).
TASKS: dict[str, Task] = {
    "safe_grab": Task("mjx_hj.envs.safe_grab", "SafeGrab"),
    "safe_wipe": Task("mjx_hj.envs.safe_wipe", "SafeWipe"),
    "stack_blocks_3": Task("mjx_hj.envs.stack_blocks", "StackBlocks3", "default_config_stack_blocks_3"),
    "stack_blocks_4": Task("mjx_hj.envs.stack_blocks", "StackBlocks4", "default_config_stack_blocks_4"),
    "drifting_boat": Task("mjx_hj.envs.toy", "DriftingBoat", panda=False, native_obs_mode="toy"),  # the evaluator's name
}
# Other names of a registered env -> its canonical name (one place for the toy env's two names).
ALIASES: dict[str, str] = {"toy": "drifting_boat"}
# The MJX Panda tasks (what `mjx-hj bench env --task all` runs).
TASK_NAMES: tuple[str, ...] = tuple(n for n, t in TASKS.items() if t.panda)


def canonical_name(name: str) -> str:
    """The registry's canonical name of ``name`` (``toy`` -> ``drifting_boat``); raises for unknown names."""
    _lookup(name)
    return ALIASES.get(name, name)


def native_obs_mode(name: str) -> str:
    """The observation mode of ``name``'s own observation (``gt``; ``toy`` for the toy env)."""
    return _lookup(name).native_obs_mode


def default_config(name: str) -> Any:
    """The config ``make(name)`` builds its env from (no overrides)."""
    _, config_function = _lookup(name).load()
    return config_function()


def make(name: str, **overrides: Any):
    """Build the env registered as ``name``; ``overrides`` replace config fields."""
    env_class, config_function = _lookup(name).load()
    config = config_function()
    if overrides:
        fields = {f.name for f in dataclasses.fields(config)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown config field(s) {bad} for {name!r}; accepted: {sorted(fields)}")
        config = dataclasses.replace(config, **overrides)
    return env_class(config)


def _lookup(name: str) -> Task:
    task = TASKS.get(ALIASES.get(name, name))
    if task is None:
        raise ValueError(f"unknown task {name!r}; accepted tasks: {sorted([*TASKS, *ALIASES])}")
    return task
