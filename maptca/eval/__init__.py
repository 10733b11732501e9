"""Evaluating policies: closed-loop episodes in the vector env, success per primitive action, reports."""
