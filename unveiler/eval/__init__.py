"""Evaluation: running policies over shipped scene cases, and summarising the episodes."""
