"""Executors: how to remove the chosen object. Importing this package registers them.

The analytic executor registers itself when imported here. The action decoder and the PPG
baseline import torch, so they are only declared here by name and module; a module is
imported the first time its executor is built.
"""

from unveiler.core.registry import register_lazy_executor
from unveiler.executors.analytic import AnalyticExecutor

register_lazy_executor("fcn", "unveiler.executors.fcn:FCNExecutor")
register_lazy_executor("ppg", "unveiler.executors.ppg:PPGExecutor")

__all__ = ["AnalyticExecutor"]
