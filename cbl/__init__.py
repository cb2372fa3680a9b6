"""cbl: the entry package, on top of the roles (`actors`, `learner`, `bridge`, `hap`), which
it wires together; no algorithm lives here.

- `cli/`: the `cbl` command line, one module per command group;
- `run/`: a run's processes: the launcher (learner and supervised actors), the learner's
  keeper, the endpoint file and the status query;
- `experiments/`: the studies behind the paper's figures (Table I, Table II, the
  exploration sweep, bootstrap, the HAP audit, plots, provenance);
- `chaos/`: fault injection and the soak;
- `bench/`: the speed benchmarks and their targets;
- `ursim/`: a UR controller emulator the genuine ur-rtde client drives;
- `certs.py`: a run's CA, certificates and mutual-TLS Zenoh profiles.
"""
