"""HTTP routes (jobs.py) and their bodies (schemas.py)."""
