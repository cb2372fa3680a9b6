"""Fault injection with real processes and real Zenoh on loopback: the cases (cases.py; the
network ones in net.py, the file ones in files.py, the fuzzer in fuzz.py), the harness that
starts runs and audits their delivery (harness.py), and the soak (soak.py)."""
