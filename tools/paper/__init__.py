"""The accuracy report (``python -m tools.paper``, see its __main__): the paper's experiments rerun
with this plant and this ECU code.  Run from the source tree; not in the wheel.

experiments: plant → quantised frames → ECU pipeline → errors against the truths (pure
computation); report: the Markdown; figures: the PNGs (matplotlib)."""
