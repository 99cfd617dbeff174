"""Hypothesis settings shared by the property tests (not a test module).

Fewer examples where speed matters more than depth (``make mutation`` runs these per mutant:
``PDPP_PROPERTY_EXAMPLES``), and no shrinking of a failure under mutmut (a killed mutant needs
no minimal example)."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, Phase, settings

PROPS = settings(
    max_examples=int(os.environ.get("PDPP_PROPERTY_EXAMPLES", "150")),
    phases=[p for p in Phase if p != Phase.shrink or "MUTANT_UNDER_TEST" not in os.environ],
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
