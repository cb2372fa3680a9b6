"""The hardware bridge, the only code that talks to hardware: perception of the scene
(ArUco: `aruco`, `aruco_files`, `calibration`, `perception`; cameras: `camera`,
`twin_camera`), the robot behind one interface (`robot`; the UR5 over ur-rtde:
`rtde_backend`, `connect_checks`, `controller_state`; the twin: `twin`), the safety every
command passes (`safety`, `safety_limits`, `operator_key`, the run log `run_log`), the sim mirror (`mirror`,
`scenes`), few-shot refinement (`few_shot`, which `cbl refine` and the bootstrap study
use without hardware), the bridge's episodes (`session`, `scene_operator`), its run on
the twin or a robot (`run`) and its place on a live run as an actor (`learner_link`)."""
