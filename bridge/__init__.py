"""The hardware bridge: perception (ArUco), robot backends (ur-rtde), the sim mirror and
few-shot refinement beside the robot; the only code that talks to hardware. So far it
holds the perception (`aruco`: detection, IPPE ambiguity, filtering, the camera-to-base
transform; its files in `aruco_files`), camera calibration (`calibration`), the robot backend interface and the UR5
over ur-rtde (`robot`), and the safety that every command passes (`safety`,
`safety_limits`, `operator_key`); the twin, the sim mirror and `cbl bridge` itself are
not built yet."""
