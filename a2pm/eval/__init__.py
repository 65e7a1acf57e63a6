"""Evaluation on real pairs with ground truth: sets, metrics, runner, reports."""

from .datasets import EvalSet, Pair, find_sets, load_set
from ..atomic import json_safe
from .runner import AREA_METHODS, evaluate_set

__all__ = ["EvalSet", "Pair", "find_sets", "load_set", "evaluate_set", "json_safe", "AREA_METHODS"]
