"""Driving a bench: rig files, driver plug-ins, the real-time loop's accounting, a socket driver.

::

    rigs/<name>.toml --load_rig--> RigConfig --open_rig--> RigDriver (a lab's factory)
        .actuator (Actuator) .camera (Camera) .health() .alarms() .truth (simulation only)
    RigSession: TimedBackend(driver) -> SafeActuator -> loop.run_loop(monitor=StepMonitor)
        real time: the loop paced by the driver's wall clock (wait_until sleeps); recorder
        behind a writer thread (writer.py); deadline misses, stage times, holds, alarms
    socket_driver.SocketDevice <--newline JSON over TCP (protocol.py)--> device.py (a simulated device)
        clock.ClockSync: device time stamps -> host time (offset + drift, min-delay envelope)

docs/hardware.md says what a driver must do.
"""

from .config import DeadlineSettings, RigConfig, load_rig, parse_rig
from .monitor import STAGES, StepMonitor, StepTiming, TimingSummary
from .plugin import Fault, RigContext, RigDriver, open_rig

__all__ = ["DeadlineSettings", "Fault", "RigConfig", "RigContext", "RigDriver", "STAGES", "StepMonitor", "StepTiming",
           "TimingSummary", "load_rig", "open_rig", "parse_rig"]
