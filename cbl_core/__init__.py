"""cbl_core: the bottom of the project, importing no role: names of tasks, methods and
seed streams (names.py); the wire protocol (wire.py), its transports and Zenoh sessions,
delivery and waiting; the run configuration (run_config.py) and the checkpoint format
(checkpoint.py); the skill model (GMM/GMR), delta theta and the policy network; the UR5's
kinematics, model and collision geometry; atomic files, errors and real-time helpers."""
