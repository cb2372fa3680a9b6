"""`cbl bench ...`: measurements of the system, not parts of it. Each module is one
benchmark (sim, gmr, hap, pipeline, robot); their targets are one table (targets.py)."""
