"""VLMs as language-conditioned failure functions (issue 15): prompts, one JSON parser, judges, metrics, the evaluation harness.

``parser.py`` reads every judge's answer; ``prompts.py`` renders the editable templates in
``prompts/``; ``backends.py`` holds the judge protocol, the OpenAI-compatible HTTP client and the
oracle; ``harness.py`` samples evaluation sets from a trajectory dataset and runs them;
``classifier.py`` is the learned failure classifier on the default encoder's frozen latents (a
judge of the same harness); ``metrics.py`` scores them next to the paper's eleven models;
``cli.py`` is ``mjx-hj vlm-eval``, ``mjx-hj vlm-train-classifier`` and ``mjx-hj vlm-report``.
"""
