"""``mopp web``: a live page of the map, the services and Pareto plans (see server.py)."""
