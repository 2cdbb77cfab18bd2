"""Stage 7: the comparison table, the figures and the report page."""
