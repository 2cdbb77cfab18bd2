"""Stage 6: metrics of archived runs and the comparison table."""
