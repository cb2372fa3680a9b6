"""HAP, the Hausdorff approximation planner: pose sets, subspaces, the roadmap and the
constraint query. Pure: kinematics and obstacle geometry in, roadmap out; it imports no
task (docs/hap.md)."""
