"""Scoring masks: metrics, the eval report, false alarms, the decision threshold."""
