"""Dagster wiring: ``Definitions``, jobs and the command-line runner (``python -m pipelines.run_main``)."""
