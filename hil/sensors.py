"""Simulated sensors: quadrature encoders, RTK GNSS, yaw-rate gyro, dual-antenna heading.

Noise is drawn from one seeded generator so that a run is reproducible from its seed.
"""

from __future__ import annotations

import math
import random
from collections import deque
from typing import NamedTuple

from tmrctl.firmware.config_records import SensorsConfig
from tmrctl.hil.plant import Plant


class GnssFixSim(NamedTuple):
    """A fix as the estimator receives it: measured at t_meas, delivered at t_arrival."""

    t_meas: float
    t_arrival: float
    east: float
    north: float
    v_east: float
    v_north: float
    heading: float | None


class SimSensors:
    """Sample the plant as the robot's sensors would."""

    def __init__(self, s: SensorsConfig, counts_per_rev: int, seed: int) -> None:
        self.rng = random.Random(seed)
        self.k_enc = counts_per_rev / (2.0 * math.pi)
        self.gnss_period = 1.0 / s.gnss_rate
        self.gnss_noise = s.gnss_noise
        self.gnss_latency = s.gnss_latency
        self.gnss_vel_noise = s.gnss_vel_noise
        self.has_gyro = s.gyro
        self.gyro_noise, self.gyro_bias = s.gyro_noise, s.gyro_bias
        self.has_heading = s.heading
        self.heading_noise = s.heading_noise
        self.next_fix = 0.0
        self.pending: deque[GnssFixSim] = deque()

    def counts(self, plant: Plant) -> tuple[int, int]:
        """Encoder counts (2048 lines x4 = 8192 per rev by default)."""
        return math.floor(plant.theta_l * self.k_enc), math.floor(plant.theta_r * self.k_enc)

    def encoder_angles(self, plant: Plant) -> tuple[float, float]:
        """Quantised sprocket angles, rad."""
        cl, cr = self.counts(plant)
        return cl / self.k_enc, cr / self.k_enc

    def gyro(self, plant: Plant) -> float | None:
        """Yaw rate with bias and white noise, or None without a gyro."""
        if not self.has_gyro:
            return None
        return plant.w + self.gyro_bias + self.rng.gauss(0.0, self.gyro_noise)

    def gnss(self, t: float, plant: Plant) -> GnssFixSim | None:
        """Measure a fix when one is due; return the oldest fix whose latency has passed."""
        if t >= self.next_fix - 1e-9:
            self.next_fix += self.gnss_period
            g = self.rng.gauss
            c, s = math.cos(plant.phi), math.sin(plant.phi)
            ve = plant.v_x * c - plant.v_y * s
            vn = plant.v_x * s + plant.v_y * c
            nv = self.gnss_vel_noise
            hd = None
            if self.has_heading:
                hd = plant.phi + g(0.0, self.heading_noise)
            self.pending.append(GnssFixSim(
                t, t + self.gnss_latency, plant.x + g(0.0, self.gnss_noise),
                plant.y + g(0.0, self.gnss_noise), ve + g(0.0, nv), vn + g(0.0, nv), hd))
        if self.pending and self.pending[0].t_arrival <= t + 1e-9:
            return self.pending.popleft()
        return None
