"""The runtime filter's former import path: :mod:`mjx_hj.safety_filter` under its old name.

``mjx_hj.filter`` shadowed the builtin ``filter`` in ``from mjx_hj import filter``, so the
module is now ``mjx_hj.safety_filter``; this alias keeps ``mjx_hj.filter.load`` and the other
names of existing scripts working.
"""

from mjx_hj.safety_filter import *  # noqa: F401,F403
from mjx_hj.safety_filter import __all__, __getattr__  # noqa: F401
