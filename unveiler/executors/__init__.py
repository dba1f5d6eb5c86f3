"""Executors: how to remove the chosen object. Importing this package registers them."""

from unveiler.executors.analytic import AnalyticExecutor

__all__ = ["AnalyticExecutor"]
