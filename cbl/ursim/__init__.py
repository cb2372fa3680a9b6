"""cbl ursim: a UR controller emulator that the genuine ur-rtde client drives.

It stands in for the robot PC's other end (a UR5 on a CB-series controller, or a UR5e on
an e-Series one) so that the bridge's whole robot path, through ur-rtde's own C++ client,
can be tested on every commit without a robot. The parts:
- `controller`: the emulated controller's state and motion (servoj's lookahead and gain,
  runtime and safety states, the RTDE watchdog), pure numpy;
- `plant`: what moves behind it (`KinematicPlant`; `twin_plant.TwinPlant`, the task's
  twin scene in wall-clock time);
- the servers: RTDE (30004), the dashboard (29999) and the script port (30003), and the
  register protocol of ur-rtde's control script;
- `camera_server`: the plant's camera, rendered frames with their capture times.
"""
