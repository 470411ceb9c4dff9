"""Optimizers of the tree controls within the input bounds: projected gradient descent and projected Newton
(a Hessian per candidate, or truncated conjugate gradients on Hessian-vector products)."""
