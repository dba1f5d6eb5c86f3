"""Selectors: which visible object to remove next. Importing this package registers them."""

from unveiler.selectors.heuristic import HeuristicSelector
from unveiler.selectors.proximity import ProximitySelector
from unveiler.selectors.random_selector import RandomSelector
from unveiler.selectors.target import TargetSelector

__all__ = ["HeuristicSelector", "ProximitySelector", "RandomSelector", "TargetSelector"]
