"""Simulated parking lot with reactive agents: layouts, behaviours, counterfactual rollouts."""
