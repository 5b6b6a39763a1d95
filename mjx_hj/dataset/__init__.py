"""Safety-critical trajectory dataset from the MJX scenes (issue 14): build, check, card, read, and a trained nominal.

``mjx_hj.dataset.open(DIR)`` reads a built dataset (``reader.py``); ``build.py`` makes one
(``mjx-hj dataset build``); ``scene.py`` is the scene, ``labels.py`` the per-step labels,
``check.py`` the consistency check and the statistics card, ``policy.py`` a behaviour-cloned nominal
(``mjx-hj dataset policy``; ``build --policy``).
"""

from __future__ import annotations

from mjx_hj.dataset.reader import Dataset, open  # noqa: A001  (the reader's name in the issue)

__all__ = ["Dataset", "open"]
