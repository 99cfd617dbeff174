"""Metrics (CONTRACT.md), baselines, tables and figures."""
