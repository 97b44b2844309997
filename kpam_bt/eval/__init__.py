"""Trials, campaigns, physics judges, metrics and reports."""
