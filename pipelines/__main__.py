"""``python -m pipelines``: the pipeline's commands (``preprocess``, ``demo``)."""

from pipelines.cli import main

main()
