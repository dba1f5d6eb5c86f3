"""Selectors: which visible object to remove next. Importing this package registers them.

The light selectors register themselves when imported here. The SRE imports torch, so it is
only declared here by name and module; its module is imported the first time it is built.
"""

from unveiler.core.registry import register_lazy_selector
from unveiler.selectors.clip import ClipSelector
from unveiler.selectors.heuristic import HeuristicSelector
from unveiler.selectors.noisy import NoisySelector
from unveiler.selectors.oracle import OracleSelector
from unveiler.selectors.proximity import ProximitySelector
from unveiler.selectors.random_selector import RandomSelector
from unveiler.selectors.target import TargetSelector
from unveiler.selectors.vlm import VLMSelector

register_lazy_selector("sre", "unveiler.selectors.sre:SRESelector")

__all__ = ["ClipSelector", "HeuristicSelector", "NoisySelector", "OracleSelector", "ProximitySelector", "RandomSelector", "TargetSelector", "VLMSelector"]
