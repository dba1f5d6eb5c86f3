"""Selectors: which visible object to remove next. Importing this package registers them."""

from unveiler.selectors.clip import ClipSelector
from unveiler.selectors.heuristic import HeuristicSelector
from unveiler.selectors.proximity import ProximitySelector
from unveiler.selectors.random_selector import RandomSelector
from unveiler.selectors.target import TargetSelector
from unveiler.selectors.vlm import VLMSelector

__all__ = ["ClipSelector", "HeuristicSelector", "ProximitySelector", "RandomSelector", "TargetSelector", "VLMSelector"]
