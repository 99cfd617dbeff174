"""Readers for the real DLP and inD formats."""
