"""The hardware bridge: perception (ArUco), robot backends (ur-rtde), the sim mirror and
few-shot refinement beside the robot; the only code that talks to hardware. (Built by a
later issue; empty until then.)"""
