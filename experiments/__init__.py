"""Closed-loop experiments, scenarios, metrics, plots and the command line."""
