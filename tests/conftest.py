"""Fixtures shared by several test modules."""

import pytest

from unveiler.eval.protocol import EvalPlan


@pytest.fixture
def planned(monkeypatch):
    """The EvalPlans an eval or experiment builds, each stopped at its configuration check."""
    plans: list[EvalPlan] = []

    def stop(self, build=False):
        plans.append(self)
        raise ValueError("stopped by the test")

    monkeypatch.setattr(EvalPlan, "check", stop)
    return plans
