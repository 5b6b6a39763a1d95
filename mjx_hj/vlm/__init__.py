"""VLMs as language-conditioned failure functions (issue 15): prompts, one JSON parser, judges, metrics, the evaluation harness.

``parser.py`` reads every judge's answer; ``prompts.py`` renders the editable templates in
``prompts/``; ``backends.py`` holds the judge protocol, the OpenAI-compatible HTTP client and the
oracle; ``harness.py`` samples evaluation sets from a trajectory dataset and runs them;
``metrics.py`` scores them next to the paper's eleven models; ``cli.py`` is ``mjx-hj vlm-eval`` and
``mjx-hj vlm-report``.
"""
