"""cbl: the entry package: the `cbl` command line and (later) the launcher. It only wires
the roles (`actors`, `learner`, `bridge`, `hap`) together; no algorithm lives here."""
