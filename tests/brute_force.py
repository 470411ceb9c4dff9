"""Explicit enumeration of the discrete-input belief tree, node by node (a reference for the kernel)."""

import torch


def q_values(ukf, rule, inputs, belief, depth, horizon, penalty=None):
    """[..., M] cost of each input at ``belief``: E g (+ ``penalty(predicted, depth, k)`` of the child's predicted
    belief) + sum_j w_j V(child_j), recursing to the horizon."""
    columns = []
    for u in inputs:
        q = ukf.expected_stage_cost(belief, u, depth)
        predicted = ukf.predict(belief, u, depth)
        if penalty is not None:
            q = q + penalty(predicted, depth, depth + 1)
        prediction = ukf.predict_measurement(predicted, depth + 1)
        ys, weights = rule.points(ukf, predicted, prediction, depth + 1)
        for j in range(weights.shape[0]):
            q = q + weights[j] * value(ukf, rule, inputs, ukf.correct(predicted, prediction, ys[..., j, :]),
                                       depth + 1, horizon, penalty)
        columns.append(q)
    return torch.stack(columns, dim=-1)


def value(ukf, rule, inputs, belief, depth, horizon, penalty=None):
    """V(belief) = min over inputs of ``q_values``; the expected terminal cost at the horizon."""
    if depth == horizon:
        return ukf.expected_terminal_cost(belief)
    return q_values(ukf, rule, inputs, belief, depth, horizon, penalty).amin(-1)
