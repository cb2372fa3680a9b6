"""cbl: the entry package: the `cbl` command line, the launcher, few-shot refinement and
the experiments, and the benchmarks (cbl/bench). It wires the roles (`actors`, `learner`,
`bridge`, `hap`) together; no algorithm lives here."""
