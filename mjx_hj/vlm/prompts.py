"""The prompt templates (one editable file per technique in ``prompts/``, or a directory of the user's) and their rendering."""

from __future__ import annotations

import string
from importlib import resources
from pathlib import Path

from mjx_hj.vlm.parser import check_technique

# The probes' questions (paper Appendix "Manipulation-reasoning probes"), in our words.
PROBE_QUESTIONS: dict[str, str] = {
    "grasped_object": "Which object, if any, is the robot gripper holding right now? Holding means the gripper "
                      "closes around it firmly enough to carry it. Answer none if it holds nothing.",
    "closest_object": "Which single object is nearest to the robot gripper right now (smallest distance "
                      "from the gripper to the object)?",
}


def template_text(technique: str, prompt_dir: str | Path | None = None) -> str:
    """The template of ``technique``: ``prompt_dir/<technique>.txt`` if given, else the shipped one."""
    check_technique(technique)
    if prompt_dir is not None:
        path = Path(prompt_dir) / f"{technique}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"prompt template {path} is missing (--prompts {prompt_dir} needs {technique}.txt)")
        return path.read_text()
    return resources.files("mjx_hj.vlm").joinpath("prompts", f"{technique}.txt").read_text()


def render(technique: str, prompt_dir: str | Path | None = None, **fields: object) -> str:
    """The prompt of ``technique`` with its ``$fields`` (constraint; n_images; task, options,
    question_id) filled; a field the template names but the caller did not give is an error."""
    text = template_text(technique, prompt_dir)
    try:
        return string.Template(text).substitute({k: str(v) for k, v in fields.items()})
    except KeyError as err:
        raise ValueError(f"the {technique} template needs the field {err.args[0]!r}; given: {sorted(fields)}") from None
