"""The belief tree: the measurement rules (which representative measurements each node branches on) and the
batched kernel that expands a tree of predicted beliefs and its expected cost in one pass per depth."""

from .kernel import BeliefTree, ChainSummary, CompiledChain, CompiledDepthStep, check_tree_size, expand_tree, tree_control_count, tree_nodes
from .rules import Expected, FirstDepths, GaussHermite, Hypotheses, MeasurementRule, NoMeasurement, SigmaPoints, aggregate

__all__ = ["BeliefTree", "ChainSummary", "CompiledChain", "CompiledDepthStep", "Expected", "FirstDepths", "GaussHermite", "Hypotheses", "MeasurementRule",
           "NoMeasurement", "SigmaPoints", "aggregate", "check_tree_size", "expand_tree", "tree_control_count",
           "tree_nodes"]
