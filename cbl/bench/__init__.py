"""`cbl bench ...` and `cbl hap coverage`: measurements of the system, not parts of it.
Each module is one benchmark (sim, gmr, hap, pipeline) or tool (hap_coverage)."""
