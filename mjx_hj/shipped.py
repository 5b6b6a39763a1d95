"""Where the shipped weights live (the repository's ``checkpoints/``) and which filters ship."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"
ENCODER = "encoder"  # checkpoints/encoder: the default encoder's weights and text states
VL_PREFIX = "vl_"  # checkpoints/<task>/vl_<kind>: a VL filter beside the GT one


def filter_path(task: str, kind: str = "general", obs_mode: str = "gt", root: Path = ROOT) -> Path:
    """``root/<task>/<kind>`` (GT) or ``root/<task>/vl_<kind>`` (VL); it may not exist."""
    return Path(root) / task / (VL_PREFIX + kind if obs_mode == "vl" else kind)


def filters(root: Path = ROOT) -> list[Path]:
    """Every shipped filter directory under ``root``: ``<task>/<kind>`` and ``<task>/vl_<kind>``
    (kind in :data:`mjx_hj.safety_filter.FILTER_KINDS`) holding a spec.json, sorted."""
    from mjx_hj.safety_filter import FILTER_KINDS

    return sorted(p.parent for p in Path(root).glob("*/*/spec.json")
                  if p.parent.name.removeprefix(VL_PREFIX) in FILTER_KINDS)


def encoder_dir(root: Path = ROOT) -> Path:
    """``root/encoder``: the shipped default encoder (mjx_hj.vl.default_encoder)."""
    return Path(root) / ENCODER
