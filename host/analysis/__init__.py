"""Analysis: run evaluation, replay, re-run, reports, figures and tables."""
