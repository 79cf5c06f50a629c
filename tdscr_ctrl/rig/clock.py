"""Clock discipline: device time stamps -> the host's time base, online.

Every message the device stamps and sends at once (``encoder``, ``heartbeat``) gives a pair
(device time ``d``, host receive time ``h``) with ``h = offset + (1 + drift) d + delay``,
``delay >= 0`` (transport and scheduling). The smallest delays are the ones that tell
the clocks apart, so the filter keeps the *minimum-delay envelope*: per window of
``window_s`` of device time the pair with the smallest ``h - d``, and fits a line
``h - d = a + b (d - d_ref)`` through the last ``windows`` of those minima (least
squares, refitted twice on the lower half of its residuals, so that windows in which
every pair was late do not tilt it). ``b`` is the drift (s/s), ``a`` the offset at ``d_ref``; until three windows
are filled and span ``min_baseline_s`` the offset is the minimum (a smaller delay simply
lowers it) and the drift 0 (a short baseline under scheduling jitter gives no drift). ``to_host(d)`` maps any
device stamp (camera ``t_taken``, encoder ``t_dev``) into host time; the filter only
sees host time.

Disagreement: a pair that arrives *before* the fit says it was sent (``h < to_host(d) -
tolerance_s``: the device clock jumped forward, or the host's back), or a fitted drift
beyond ``max_drift`` (a device clock that is not a clock) is flagged
(:attr:`disagreements`, :meth:`take_alarms`) and the envelope starts again from that
pair, so the estimate follows a stepped clock instead of staying wrong.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockSettings:
    window_s: float = 0.25  # device time per envelope window
    windows: int = 40  # envelope minima kept for the fit (10 s)
    tolerance_s: float = 5e-3  # a pair this much before its fitted send time is a disagreement
    max_drift: float = 1e-3  # |drift| above this (1000 ppm) is a disagreement
    min_baseline_s: float = 4.0  # the drift is fitted once the envelope spans this much device time


class ClockSync:
    """Online offset + drift of a device clock against the host's (see the module docstring)."""

    def __init__(self, settings: ClockSettings | None = None):
        self.settings = settings or ClockSettings()
        self.disagreements = 0
        self._alarms: list[str] = []
        self.reset()

    def reset(self) -> None:
        self._minima: deque[tuple[float, float]] = deque(maxlen=self.settings.windows)  # (d, h - d)
        self._win_start = math.nan
        self._win_best: tuple[float, float] | None = None
        self.offset_s = math.nan  # a: h - d at d_ref (s)
        self.drift = 0.0  # b (s/s)
        self.d_ref = 0.0
        self.samples = 0

    @property
    def established(self) -> bool:
        """The envelope spans ``min_baseline_s``: the fit is a line, disagreements are flagged."""
        return len(self._minima) >= 3 and self._minima[-1][0] - self._minima[0][0] >= self.settings.min_baseline_s

    @property
    def ready(self) -> bool:
        return math.isfinite(self.offset_s)

    def to_host(self, t_dev_s: float) -> float:
        """Host time of device time ``t_dev_s`` (NaN before the first pair)."""
        return t_dev_s + self.offset_s + self.drift * (t_dev_s - self.d_ref)

    def delay_s(self, t_dev_s: float, t_host_s: float) -> float:
        """The delay of a pair beyond the envelope (>= 0 when the clocks agree)."""
        return t_host_s - self.to_host(t_dev_s)

    def add(self, t_dev_s: float, t_host_s: float) -> None:
        """One pair (device send stamp, host receive time)."""
        if not (math.isfinite(t_dev_s) and math.isfinite(t_host_s)):
            return
        s = self.settings
        o = t_host_s - t_dev_s
        if self.established and o < self.to_host(t_dev_s) - t_dev_s - s.tolerance_s:
            self._flag(f"clock: a device message arrived {1e3 * (self.to_host(t_dev_s) - t_host_s):.2f} ms before "
                       f"its fitted send time (device clock stepped?); re-synchronising")
            self.reset()
        self.samples += 1
        if math.isnan(self._win_start) or t_dev_s < self._win_start:
            self._win_start, self._win_best = t_dev_s, (t_dev_s, o)
        elif t_dev_s - self._win_start >= s.window_s:
            self._minima.append(self._win_best)
            self._win_start, self._win_best = t_dev_s, (t_dev_s, o)
        elif o < self._win_best[1]:
            self._win_best = (t_dev_s, o)
        else:
            return  # the envelope's points are unchanged: so is the fit
        self._fit()

    def _fit(self) -> None:
        pts = list(self._minima) + ([self._win_best] if self._win_best is not None else [])
        if len(self._minima) < 3 or pts[-1][0] - pts[0][0] < self.settings.min_baseline_s:
            self.d_ref, self.offset_s, self.drift = pts[-1][0], min(p[1] for p in pts), 0.0
            return
        # least squares, then twice again on the lower half of the residuals: the envelope's
        # lower edge, not windows whose every pair was late (a starved receiver, a busy device)
        for _ in range(3):
            n = len(pts)
            md = sum(p[0] for p in pts) / n
            mo = sum(p[1] for p in pts) / n
            sdd = sum((p[0] - md) ** 2 for p in pts)
            b = sum((p[0] - md) * (p[1] - mo) for p in pts) / sdd if sdd > 0 else 0.0
            if n < 6:
                break
            res = sorted(p[1] - mo - b * (p[0] - md) for p in pts)
            cut = res[(n - 1) // 2]
            pts = [p for p in pts if p[1] - mo - b * (p[0] - md) <= cut]
        # the line through the centroid, lowered so that no kept minimum lies below it
        a = min(p[1] - b * (p[0] - md) for p in pts)
        self.d_ref, self.offset_s, self.drift = md, a, b
        if abs(b) > self.settings.max_drift:
            self._flag(f"clock: fitted drift {b * 1e6:.0f} ppm exceeds {self.settings.max_drift * 1e6:.0f} ppm")
            last = pts[-1]
            self.reset()
            self._win_start, self._win_best = last[0], last
            self.d_ref, self.offset_s = last

    def _flag(self, text: str) -> None:
        self.disagreements += 1
        self._alarms.append(text)

    def take_alarms(self) -> list[str]:
        out, self._alarms = self._alarms, []
        return out
