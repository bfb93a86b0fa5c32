"""Metrics, offline runs, sweeps, tables and plots."""
