"""`cbl bench robot`: the robot path's real-time figures, through the genuine ur-rtde
client against `cbl ursim` in a child process. The tests assert what the bridge does
(the order of stops and holds, the step clamp); how fast it does it on this host is
measured here, as ratios to the servo period.

1. Servo cadence: `seconds` of waypoints at the skill's period along a circle; the gaps
   between servoL calls (median, p99, max over the period), missed deadlines, the largest
   commanded step of one period against the loop's limit, and the TCP's lag behind the
   commanded pose.
2. Stop latency: `backend.stop()` (servoStop, answered by the control script) from call to
   return, `trials` times.
3. Stale markers: the safety watchdog's tick cadence, and the time from the markers going
   stale to the servoStop it sends, `trials` times.
4. The emulator's own periods: how many outlasted their period (its packages came late).
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

SKILL_PERIOD = 0.05  # s: bridge.session's waypoint period
MARKER_MAX_AGE = 0.05  # s, in stage 3


class _TimedControl:
    """The genuine RTDEControlInterface, with the monotonic time of each servoL and
    servoStop call noted (pybind11 objects take no attributes, hence a wrapper)."""

    def __init__(self, inner):
        self._inner, self.servo_l, self.servo_stop = inner, [], []

    def servoL(self, *args):
        self.servo_l.append(time.monotonic())
        return self._inner.servoL(*args)

    def servoStop(self, *args):
        self.servo_stop.append(time.monotonic())
        return self._inner.servoStop(*args)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _ms(x) -> float:
    return round(1000.0 * float(x), 3)


def _servo_cadence(backend, control, seconds: float) -> dict:
    backend.resume()
    start = backend.tcp_pose()
    n0, lags, refused = len(control.servo_l), [], 0
    stale0 = backend.stale_stops
    t_next = time.monotonic()
    for k in range(int(seconds / SKILL_PERIOD)):
        a = 2 * np.pi * k * SKILL_PERIOD / 3.0  # a 5 cm circle in 3 s: 0.1 m/s
        w = start.copy()
        w[:2] += 0.05 * np.array([np.cos(a) - 1.0, np.sin(a)])
        if not backend.servo_to(w):  # held (late output): go on as the bridge would, from where it stands
            refused += 1
            backend.resume()
        lags.append(float(np.linalg.norm(backend.tcp_pose()[:3] - backend.commanded_pose()[:3])))
        t_next += SKILL_PERIOD
        time.sleep(max(0.0, t_next - time.monotonic()))
    gaps = np.diff(control.servo_l[n0:])
    p = backend.period
    if len(gaps) == 0:
        gaps = np.array([np.inf])
    return {"servo_calls": int(len(gaps) + 1), "waypoints_refused": refused,
            "stale_holds": backend.stale_stops - stale0, "gap_median_over_period": round(float(np.median(gaps)) / p, 3),
            "gap_p99_over_period": round(float(np.percentile(gaps, 99)) / p, 3),
            "gap_max_over_period": round(float(np.max(gaps)) / p, 3),
            "gaps_over_1.5_periods": int(np.sum(gaps > 1.5 * p)),
            "missed_deadlines": backend.missed_deadlines, "stalls": backend.stalls, "max_step_mm": round(backend.max_step_mm, 3),
            "step_limit_mm": round(1000 * backend.speed * p, 3), "tcp_lag_mean_mm": round(1000 * np.mean(lags), 2)}


def _stop_latency(backend, trials: int) -> dict:
    out = []
    for _ in range(trials):
        backend.resume()
        backend.servo_to(backend.tcp_pose() + [0.01, 0, 0, 0, 0, 0])
        time.sleep(0.2)
        t0 = time.monotonic()
        backend.stop()
        out.append(time.monotonic() - t0)
    backend.resume()
    return {"stop_ms": [_ms(x) for x in out], "stop_median_over_period": round(float(np.median(out)) / backend.period, 3)}


def _stale_markers(backend, control, trials: int, log_dir: Path) -> dict:
    from bridge.safety import SafetyLimits, SafetyMonitor

    latencies, cadences = [], []
    for trial in range(trials):
        backend.resume()
        monitor = SafetyMonitor(SafetyLimits(marker_max_age=MARKER_MAX_AGE), backend, log_dir / f"stale{trial}.jsonl")
        ticks = []
        tick = monitor.tick
        monitor.tick = lambda now: (ticks.append(now), tick(now))[1]
        n_stop = len(control.servo_stop)
        monitor.start_watchdog()
        t_feed = time.monotonic()
        monitor.feed_markers(t_feed, {"end_effector": 0.0})
        monitor.command(backend.commanded_pose() + [0.002, 0, 0, 0, 0, 0], SKILL_PERIOD)
        end = time.monotonic() + 1.0
        while len(control.servo_stop) == n_stop and time.monotonic() < end:
            time.sleep(0.001)
        monitor.close()
        if len(control.servo_stop) > n_stop:
            latencies.append(control.servo_stop[n_stop] - (t_feed + MARKER_MAX_AGE))
        cadences.extend(np.diff(ticks))
    backend.resume()
    p = backend.period
    return {"stale_to_stop_ms": [_ms(x) for x in latencies],
            "stale_to_stop_median_over_period": round(float(np.median(latencies)) / p, 3) if latencies else None,
            "watchdog_tick_median_over_period": round(float(np.median(cadences)) / p, 3) if cadences else None}


def bench_robot(seconds: float = 5.0, trials: int = 5, host: str = "127.0.0.91",
                progress: bool = True) -> dict:
    from bridge.rtde_backend import RTDEBackend
    from cbl.ursim.process import EmulatorProcess
    from rtde_control import RTDEControlInterface

    model, frequency = "ur5", 125.0  # the bridge drives a UR5 only (its connect checks refuse a UR5e)
    made = []

    def control_factory(h, f, **kw):
        made.append(_TimedControl(RTDEControlInterface(h, f, **kw)))
        return made[-1]

    say = print if progress else (lambda *a, **k: None)
    emulator = EmulatorProcess(host, "--model", model)
    try:
        with tempfile.TemporaryDirectory() as tmp, \
                RTDEBackend(host, frequency=frequency, control_factory=control_factory) as backend:
            control = made[-1]
            say(f"[bench robot] {model} at {frequency:.0f} Hz: {seconds:.0f} s of servoL")
            servo = _servo_cadence(backend, control, seconds)
            say(f"[bench robot] stop latency, {trials} trials")
            stop = _stop_latency(backend, trials)
            say(f"[bench robot] stale markers, {trials} trials")
            stale = _stale_markers(backend, control, trials, Path(tmp))
            realtime = backend.realtime
    finally:
        emu = emulator.close()
    periods = max(1, int(emu.get("periods") or 0))
    return {"model": model, "frequency": frequency, "period_ms": _ms(1 / frequency), "cpus": os.cpu_count(),
            "bridge_realtime": realtime, "servo": servo, "stop": stop, "stale_markers": stale,
            "emulator": {"realtime": emu.get("realtime"), "periods": emu.get("periods"),
                         "long_periods": emu.get("long_periods"),
                         "long_period_fraction": round((emu.get("long_periods") or 0) / periods, 4),
                         "max_work_ms": emu.get("max_work_ms"), "max_lateness_ms": emu.get("max_lateness_ms"),
                         "watchdog_expiries": emu.get("watchdog_expiries")}}


def report_lines(r: dict) -> list:
    """`cbl bench robot`'s table, one line a figure."""
    s, st, sm, e = r["servo"], r["stop"], r["stale_markers"], r["emulator"]
    lines = [f"robot path through ur-rtde against cbl ursim --model {r['model']} ({r['frequency']:.0f} Hz, "
             f"period {r['period_ms']} ms; servo loop SCHED_FIFO: {r['bridge_realtime']}, emulator: {e['realtime']})"]
    for name, v in [
        ("servoL gap / period: median, p99, max", f"{s['gap_median_over_period']}, {s['gap_p99_over_period']}, "
                                                   f"{s['gap_max_over_period']}"),
        ("servoL gaps over 1.5 periods", f"{s['gaps_over_1.5_periods']} of {s['servo_calls'] - 1}"),
        ("holds for late controller output (waypoints refused)", f"{s['stale_holds']} ({s['waypoints_refused']})"),
        ("missed deadlines (of them stalls, over the lookahead)", f"{s['missed_deadlines']} ({s['stalls']})"),
        ("largest step of a period / limit (mm)", f"{s['max_step_mm']} / {s['step_limit_mm']}"),
        ("TCP lag behind the commanded pose, mean (mm)", s["tcp_lag_mean_mm"]),
        ("stop() call to return / period, median", st["stop_median_over_period"]),
        ("markers stale to servoStop / period, median", sm["stale_to_stop_median_over_period"]),
        ("safety watchdog tick / period, median", sm["watchdog_tick_median_over_period"]),
        ("emulator periods that outlasted their period", f"{e['long_periods']} of {e['periods']}"),
    ]:
        lines.append(f"  {name:54s} {v}")
    return lines
