"""The hardware bridge: perception (ArUco), robot backends (ur-rtde), the sim mirror and
few-shot refinement beside the robot; the only code that talks to hardware. It holds no
code yet: `cbl bridge` does not exist in this version."""
