"""The studies behind the paper's figures and this project's own: Table I and Fig. 4
(table1.py, table1_report.py), Table II (table2.py), the exploration sweep (exploration.py),
bootstrapping (bootstrap.py), the HAP audit (hap_audit.py) and the demonstrations' coverage
of a roadmap (demo_coverage.py), the learning-curve plots (plots.py), and the one
provenance helper (provenance.py)."""
