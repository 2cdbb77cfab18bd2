"""The command line (thin: parsing, progress and printing only)."""
