"""The exact multi-objective (Pareto) path search: plain data in, the complete Pareto set out."""
