"""The hardware bridge: perception (ArUco), robot backends (ur-rtde), the sim mirror and
few-shot refinement beside the robot; the only code that talks to hardware. So far it
holds the perception (`aruco`: detection, IPPE ambiguity, filtering, the camera-to-base
transform) and camera calibration (`calibration`); `cbl bridge` itself is not built yet."""
