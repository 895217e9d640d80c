"""The per-tick math of the double-loop controller. Nothing here imports cvxpy or matplotlib."""
