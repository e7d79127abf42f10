"""Configuration: one TOML schema, validated at start, shared by sim, service, bench, replay.

Every key has a type, a default and an allowed range (or set of choices). Loading merges,
in order: the built-in defaults, an optional robot file (``--robot``), an optional config
file, and ``--set section.key=value`` overrides. Every problem found is collected and
reported together as a :class:`ConfigError` whose lines name the key and what is allowed.

``load`` returns a :class:`Config`: typed, frozen records, one per section
(``cfg.robot.m``, ``cfg.gnss_ntrip.host``), generated from ``SCHEMA`` into
``config_records.py`` by ``config_gen.py``. ``replace`` changes keys (re-validated),
``as_dict`` serializes (MCAP metadata, JSON, TOML) and ``from_dict`` reads one back.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from tmrctl.firmware.config_records import SECTIONS, Config

__all__ = ["SCHEMA", "SECTIONS", "Config", "ConfigError", "Key", "as_dict", "from_dict",
           "load", "replace", "section", "section_kwargs", "to_toml"]

# UART rates a u-blox (or Unicore) GNSS receiver supports; anything else is a typo.
GNSS_BAUD_RATES = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)


class ConfigError(ValueError):
    """One or more configuration problems; ``problems`` lists them, one line each."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = problems
        super().__init__("\n".join(problems))


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default and allowed values."""

    default: Any
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    doc: str = ""
    length: int | None = None  # for lists of floats

    def kind(self) -> type:
        return type(self.default)

    def allowed(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if isinstance(self.default, bool):
            return "true or false"
        if isinstance(self.default, list):
            return f"a list of {self.length} numbers"
        if isinstance(self.default, str):
            return "a string"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"a {'whole number' if isinstance(self.default, int) else 'number'} in [{lo}, {hi}]"


def K(default: Any, lo: float | None = None, hi: float | None = None, doc: str = "",
      choices: tuple[str, ...] | None = None, length: int | None = None) -> Key:
    return Key(default, lo, hi, choices, doc, length)


SCHEMA: dict[str, dict[str, Key]] = {
    "robot": {
        "m": K(16.3, 1.0, 500.0, "total mass, kg (Table 1)"),
        "b": K(0.65, 0.1, 3.0, "track spacing, m (Table 1)"),
        "L": K(0.681, 0.1, 5.0, "track contact length, m (Table 1)"),
        "track_width": K(0.11, 0.01, 1.0, "track width, m (Table 1)"),
        "r": K(0.10, 0.01, 1.0, "drive sprocket radius, m (Table 1)"),
        "Iz": K(1.5, 0.01, 500.0, "yaw inertia, kg m^2 (assumed)"),
        "J": K(0.05, 1e-4, 10.0, "track + sprocket + rotor inertia per side, kg m^2 (assumed)"),
        "mu_w": K(0.05, 0.0, 10.0, "internal viscous loss, N m s/rad (assumed)"),
        "torque_max": K(10.0, 0.1, 1000.0, "sprocket torque limit, N m (assumed)"),
        "wheel_speed_max": K(25.0, 1.0, 500.0, "sprocket speed limit, rad/s (assumed)"),
        "torque_lag": K(0.002, 0.0, 0.1, "drive current-loop time constant, s (assumed)"),
        "counts_per_rev": K(8192, 4, 10_000_000, "encoder counts per sprocket rev (2048 x4)"),
    },
    "controller": {
        "type": K("smc", choices=("smc", "pid"), doc="upper + lower control law"),
        "inner_rate": K(500.0, 100.0, 5000.0, "wheel-speed (torque) loop rate, Hz"),
        "outer_rate": K(50.0, 5.0, 1000.0, "kinematic loop rate, Hz"),
        "lambda1": K(3.0, 0.0, 50.0, "sliding surface integral weight, 1/s (Table 2)"),
        "k_y": K(2.0, 0.0, 50.0, "lateral error folding gain, 1/m"),
        "crab_feedforward": K(True, doc="feed the reference's side-slip (crab) angle of "
                              "eqs 2, 8 forward into the heading surface"),
        "mu_t": K(0.5, 0.05, 5.0, "nominal lateral friction of the crab feed-forward (eq 2)"),
        "k_yaw_rate": K(1.5, 0.0, 20.0, "SMC: measured yaw-rate error fed back into the "
                        "differential wheel speed (a sluggish hull)"),
        "alpha1": K(10.0, 0.0, 1000.0, "adaptation gain of the sqrt term (Table 2)"),
        "alpha2": K(5.0, 0.0, 1000.0, "adaptation gain of the linear term (Table 2)"),
        "k_a0": K(0.5, 0.0, 100.0, "initial / leakage target of the sqrt gain"),
        "k_b0": K(2.0, 0.0, 100.0, "initial / leakage target of the linear gain"),
        "k_a_max": K(5.0, 0.0, 1000.0, "cap of the sqrt gain"),
        "k_b_max": K(20.0, 0.0, 1000.0, "cap of the linear gain"),
        "dead_zone": K(0.01, 0.0, 1.0, "no adaptation while |s| is below this"),
        "leakage": K(0.5, 0.0, 100.0, "sigma-modification rate pulling gains to k_0, 1/s"),
        "slip_compensation": K(True, doc="divide wheel-speed references by (1 - s_hat) (eq 39)"),
        "mu1": K(1.5, 0.0, 1000.0, "super-twisting sqrt gain (Table 2)"),
        "mu2": K(2.0, 0.0, 1000.0, "super-twisting integral weight (Table 2)"),
        "mu3": K(30.0, 0.0, 10000.0, "super-twisting integral rate (Table 2: 7)"),
        "mu4": K(25.0, 0.0, 1000.0, "boundary-layer gain, N m (Table 2)"),
        "delta_s": K(18.0, 0.01, 100.0, "boundary layer width, rad/s"),
        "delta_i": K(0.3, 0.001, 100.0, "boundary layer of the super-twisting integral, rad/s"),
        "kp": K(29.3, 0.0, 1000.0, "PID baseline proportional gain, rad/s per m (tuned: "
                "benchmarks/tune_pid.py)"),
        "ki": K(43.7, 0.0, 1000.0, "PID baseline integral gain (tuned: benchmarks/tune_pid.py)"),
        "paper_kp": K(15.0, 0.0, 1000.0, "the paper's PID proportional gain (Table 2), "
                      "--compare's third column"),
        "paper_ki": K(1.0, 0.0, 1000.0, "the paper's PID integral gain (Table 2)"),
        "inner_kp": K(2.0, 0.0, 1000.0, "PID baseline wheel-speed P gain, N m s/rad"),
        "inner_ki": K(20.0, 0.0, 10000.0, "PID baseline wheel-speed I gain, N m/rad"),
    },
    "observer": {
        "kappa": K(3.0, 0.01, 1000.0, "slip observer bandwidth, 1/s (eq 18)"),
        "kappa_prescribed": K(100.0, 0.01, 1000.0,
                              "kappa used with the prescribed plant (Table 2)"),
        "hold_speed": K(0.05, 0.0, 1.0, "hold the estimate below this track speed, m/s"),
        "s_min": K(-0.5, -1.0, 0.0, "lower clip of the slip estimate"),
        "s_max": K(0.8, 0.0, 0.95, "upper clip of the slip estimate"),
        "freeze_on_saturation": K(True, doc="freeze the estimate while a torque saturates"),
    },
    "estimator": {
        # the filter's noise model (docs/model.md section 9); defaults: the F9P's RTK
        # fixed figures and the simulated sensors
        "pos_sigma": K(0.01, 1e-4, 10.0, "GNSS position noise assumed, 1 sigma, m"),
        "vel_sigma": K(0.02, 1e-4, 10.0, "GNSS velocity noise assumed, 1 sigma, m/s"),
        "heading_sigma": K(0.005, 1e-4, 1.0, "dual-antenna heading noise assumed, rad"),
        "gyro_arw": K(3e-4, 1e-6, 1.0, "gyro angle random walk, rad/sqrt(s)"),
        "bias_rw": K(3e-5, 0.0, 1.0, "gyro bias random walk, rad/s/sqrt(s)"),
        "speed_rw": K(0.0003, 0.0, 1.0, "speed scale (longitudinal slip) random walk, 1/sqrt(s)"),
        "turn_rw": K(0.0003, 0.0, 1.0, "random walk of the slip's growth with the turning "
                     "rate, s/rad/sqrt(s)"),
        "odo_along": K(0.0005, 0.0, 1.0, "odometry speed noise along the track, per m/s of "
                       "speed, 1/sqrt(Hz)"),
        "odo_across": K(0.001, 0.0, 1.0, "odometry speed noise across the track, per m/s of "
                        "speed, 1/sqrt(Hz)"),
        "odo_turn": K(0.005, 0.0, 1.0, "odometry speed noise along the track, per m/s^2 of "
                      "speed times turning rate, 1/sqrt(Hz)"),
        "side_rel": K(0.1, 0.0, 10.0, "relative uncertainty of eq 8's side slip"),
        "odo_acc": K(0.1, 0.0, 10.0, "odometry speed error per m/s^2 of the encoders' "
                     "acceleration (slip from the tractive force), s"),
        "yaw_rel": K(0.1, 0.0, 1.0, "no gyro: relative error of the encoder yaw"),
        "force_sd": K(0.002, 0.0, 1.0, "initial uncertainty of the slip's growth with the "
                      "tractive force, 1/N"),
        "force_rw": K(5e-5, 0.0, 1.0, "random walk of the slip's growth with the tractive "
                      "force, 1/N/sqrt(s)"),
        "force_lp": K(10.0, 0.1, 1000.0, "low-pass of the sprocket acceleration in the "
                      "tractive force, Hz"),
        "force_lin": K(30.0, 0.0, 1e4, "tractive force per track beyond which the slip "
                       "model does not hold, N"),
        "slip_out": K(0.5, 0.0, 1.0, "slip uncertainty beyond force_lin (a share of the "
                      "distance driven)"),
        "speed_bandwidth": K(150.0, 1.0, 5000.0, "wheel-speed tracking observer bandwidth, rad/s"),
        "gnss_latency": K(0.05, 0.0, 1.0, "GNSS fix latency assumed by the estimator, s"),
        "min_course_speed": K(0.1, 0.0, 10.0, "use GNSS course for heading above this, m/s"),
    },
    "sensors": {
        "gnss_rate": K(10.0, 0.5, 100.0, "GNSS fix rate, Hz"),
        "gnss_noise": K(0.01, 0.0, 10.0, "GNSS horizontal noise (1 sigma), m"),
        "gnss_latency": K(0.05, 0.0, 1.0, "GNSS fix latency, s"),
        "gnss_vel_noise": K(0.02, 0.0, 10.0, "GNSS velocity noise (1 sigma), m/s"),
        "gyro": K(True, doc="yaw-rate gyro fitted"),
        "gyro_noise": K(0.005, 0.0, 1.0, "gyro white noise (1 sigma per sample), rad/s"),
        "gyro_bias": K(0.01, -1.0, 1.0, "gyro constant bias, rad/s"),
        "heading": K(False, doc="dual-antenna GNSS heading fitted"),
        "heading_noise": K(0.005, 0.0, 1.0, "dual-antenna heading noise (1 sigma), rad"),
    },
    "sim": {
        "plant": K("terrain", choices=("terrain", "prescribed"), doc="robot plant model"),
        "terrain": K("lawn", doc="terrain preset name or TOML file"),
        "sensing": K("ideal", choices=("ideal", "rtk"), doc="true state or noisy sensors"),
        "trajectory": K("figure8", doc="figure8, circle, line or a CSV file"),
        "duration": K(0.0, 0.0, 86400.0,
                      "run length, s (sim, demo and the service's runs); 0: the path's own "
                      "length, one lap of a closed path; closed paths run more laps"),
        "plant_rate": K(1000.0, 1000.0, 100000.0, "plant integration rate, Hz"),
        "encoder_reversed": K("none", choices=("none", "left", "right"),
                              doc="bench: that encoder counts backwards (to test tmrctl "
                              "commission encoders)"),
        "lifted": K(False, doc="bench: tracks off the ground (tmrctl commission torque)"),
        "encoder_rate": K(0.0, 0.0, 20000.0, "bench: the encoder card's cycle rate on its "
                          "own clock, half a cycle off the ticks, Hz "
                          "(hil/peers/encoder/card_clock.py); 0: one cycle latched with each "
                          "inner tick"),
        "seed": K(1, 0, 2**31 - 1, "random seed of the sensor noise"),
        "initial_offset": K([0.0, 0.1, 0.0], length=3,
                            doc="initial pose offset from the reference start, body frame "
                            "[dx m, dy m, dphi rad] (Section 4.1: 0.1 m)"),
        "slip_left": K("0.2*cos(t)", doc="prescribed plant: left slip as a function of t"),
        "slip_right": K("0.2*cos(t)", doc="prescribed plant: right slip as a function of t"),
        "sigma": K(0.1, 0.005, 10.0, "shear relaxation length, m"),
        "bench_max_late": K(0.02, 0.001, 10.0, "HIL bench: an encoder cycle or GNSS epoch "
                            "later than this marks the run invalid (bench lost real time), s"),
        "bench_late_share": K(0.02, 0.0, 1.0, "HIL bench: share of plant steps more than an "
                              "inner period behind that marks the run invalid"),
        "standstill_s": K(5.0, 0.0, 3600.0, "sensing rtk: the robot stands this long, "
                          "ARMED with RTK, before the run's t = 0: the estimator runs on the "
                          "standing robot's sensors (its own noise stream), as on the robot "
                          "before a start, and learns the gyro bias at standstill; 0: the "
                          "run starts with a cold estimator"),
        "soft_start": K(False, doc="start the simulated run with the trajectory.ramp_s "
                        "soft start (default: the paper's step start, as in Table 3)"),
        "brake_torque": K(20.0, 0.0, 1000.0, "bench plant: holding torque of each "
                          "sprocket's spring-applied brake, N m"),
        "gnss_receiver": K("factory", choices=("factory", "configured"),
                           doc="bench receiver's state at power-up: the F9P's factory "
                           "default (1 Hz, 5-decimal NMEA) or as the service sets it"),
        "gnss_corrections": K("radio", choices=("radio", "ntrip"),
                              doc="bench receiver's RTCM3: from a base radio on UART2 "
                              "(always fresh) or what arrives on its port (NTRIP)"),
        "rtk_float_after": K(3.0, 0.0, 600.0, "bench receiver: RTK fixed -> float this "
                             "long after the last correction, s"),
        "rtk_dgps_after": K(20.0, 0.0, 3600.0, "bench receiver: float -> DGPS, s"),
        "rtk_single_after": K(60.0, 0.0, 3600.0, "bench receiver: DGPS -> single, s"),
        "ntrip_rate": K(1.0, 0.1, 20.0, "bench caster: epochs of RTCM3 (1005, 3 x MSM7, "
                        "1230) per second, ~0.7 kB each"),
        "rtk_converge": K(5.0, 0.0, 600.0, "bench receiver: float -> RTK fixed this long "
                          "after corrections (re)start, s"),
    },
    "plant": {  # the simulated robot's truth; -1: the controller's model value robot.*
        "m": K(-1.0, -1.0, 500.0, "simulated mass, kg (-1: robot.m)"),
        "Iz": K(-1.0, -1.0, 500.0, "simulated yaw inertia, kg m^2 (-1: robot.Iz)"),
        "J": K(-1.0, -1.0, 10.0, "simulated track inertia per side, kg m^2 (-1: robot.J)"),
        "mu_w": K(-1.0, -1.0, 10.0, "simulated internal viscous loss, N m s/rad "
                  "(-1: robot.mu_w)"),
        "torque_lag": K(-1.0, -1.0, 0.1, "simulated drive lag, s (-1: robot.torque_lag)"),
    },
    "plc": {
        "interface": K("s7", choices=("s7", "modbus"), doc="PLC protocol"),
        "host": K("127.0.0.1", doc="PLC address"),
        "port": K(102, 1, 65535, "PLC port (S7: 102, Modbus: 502)"),
        "rack": K(0, 0, 7, "S7 rack"),
        "slot": K(1, 0, 31, "S7 slot (S7-1200: 1)"),
        "db_command": K(100, 1, 65535, "S7 DB of the command block"),
        "db_status": K(101, 1, 65535, "S7 DB of the status block"),
        "unit": K(1, 0, 247, "Modbus unit id"),
        "timeout": K(0.01, 0.0005, 1.0, "I/O timeout of one exchange, s"),
        "watchdog": K(0.05, 0.005, 5.0, "PLC life-counter watchdog (PLC side), s"),
        "link_grace": K(0.04, 0.0, 1.0, "no good exchange for this long: link lost, s "
                                               "(below the PLC watchdog)"),
        "one_exchange": K(False, doc="one round trip a tick: the status is read back with "
                          "the command (S7: both jobs pipelined; Modbus: FC23); needs a PLC "
                          "that allows it"),
    },
    "encoder": {
        "interface": K("socketcan", choices=("socketcan", "udp_multicast", "virtual"),
                       doc="python-can interface of the encoder counter card"),
        "channel": K("can0", doc="CAN channel (udp_multicast: a group address)"),
        "port": K(43113, 1024, 65535, "udp_multicast port"),
        "stale_after": K(0.01, 0.001, 1.0, "no frame for this long: stale, s"),
        "left_direction": K("forward", choices=("forward", "reversed"),
                            doc="left encoder count direction (tmrctl commission encoders)"),
        "right_direction": K("forward", choices=("forward", "reversed"),
                             doc="right encoder count direction"),
        "gyro_direction": K("forward", choices=("forward", "reversed"),
                            doc="gyro sign: reversed when it reads clockwise as positive"),
        "direct_socket": K(True, doc="read socketcan/udp_multicast frames from python-can's "
                           "socket directly (false: python-can's recv, one can.Message a "
                           "frame)"),
    },
    "gnss": {
        "enabled": K(True, doc="GNSS receiver fitted"),
        "port": K("/dev/ttyACM0", doc="serial port of the ZED-F9P"),
        "baudrate": K(115200, 4800, 921600, "serial baud rate"),
        "origin_lat": K(48.0, -90.0, 90.0, "ENU origin latitude, deg"),
        "origin_lon": K(11.0, -180.0, 180.0, "ENU origin longitude, deg"),
        "origin_h": K(500.0, -1000.0, 10000.0, "ENU origin ellipsoidal height, m"),
        "min_quality": K("float", choices=("fixed", "float", "single"),
                         doc="lowest fix quality the estimator uses"),
        "max_bytes_per_tick": K(256, 16, 65536, "bytes the loop reads from the port per "
                                "tick at most (the rest waits for the next tick)"),
        "max_speed": K(10.0, 0.1, 1000.0, "fixes with a faster ground speed are refused "
                       "as implausible, m/s"),
        "configure": K(True, doc="configure the receiver over UBX at start (rate, "
                       "high-precision NMEA, messages, baud); false: set up by hand"),
        "config_layers": K("ram", choices=("ram", "ram+bbr", "ram+bbr+flash"),
                           doc="where the start-up configuration is stored"),
        "config_timeout": K(1.0, 0.05, 10.0, "wait this long for each ACK-ACK, s"),
    },
    "gnss.ntrip": {
        "enabled": K(False, doc="fetch RTK corrections from an NTRIP caster"),
        "host": K("", doc="caster host name or address"),
        "port": K(2101, 1, 65535, "caster port"),
        "mountpoint": K("", doc="mountpoint (stream) name"),
        "version": K(2, 1, 2, "NTRIP protocol version (1 or 2)"),
        "user": K("", doc="caster user name (never logged)"),
        "password_file": K("", doc="file holding the password (mode 0600 or 0640)"),
        "tls": K(False, doc="connect with TLS (NTRIP over HTTPS)"),
        "gga_interval": K(10.0, 0.0, 3600.0, "send the position (GGA) this often for VRS "
                          "and nearest-base casters, s (0: never)"),
        "backoff_min": K(1.0, 0.1, 600.0, "first reconnect delay, s (doubles)"),
        "backoff_max": K(30.0, 0.1, 3600.0, "longest reconnect delay, s"),
        "timeout": K(10.0, 0.1, 600.0, "connect / header / silent-stream timeout, s"),
    },
    "safety": {
        "encoder_stale_ticks": K(3, 1, 1000, "stale encoder data for this many ticks: stop"),
        "gnss_degraded_timeout": K(2.0, 0.0, 60.0, "run on odometry this long, s"),
        "tracking_error_limit": K(1.0, 0.01, 100.0, "tracking error limit, m"),
        "torque_saturation_limit": K(1.0, 0.01, 60.0, "torque at its limit this long, s"),
        "controlled_stop_decel": K(1.0, 0.05, 10.0, "controlled stop: deceleration of the "
                                   "speed references to standstill, m/s^2"),
        "standstill_speed": K(0.02, 0.001, 0.5, "standstill: encoder track speeds at or "
                              "below this, m/s"),
        "standstill_hold": K(0.04, 0.0, 1.0, "standstill: ... held for this long, s"),
        "stop_timeout": K(1.0, 0.05, 30.0, "controlled stop: no standstill this long past "
                          "speed / decel: brakes applied anyway, s"),
        "brake_confirm": K(0.2, 0.005, 5.0, "controlled stop: the PLC must report the brakes "
                           "engaged within this, else SAFE_STOP, s"),
        "loop_stall_limit": K(0.025, 0.004, 1.0, "a tick this long after the previous one "
                              "while torque is produced: SAFE_STOP (loop stall), s"),
        "start_distance": K(0.5, 0.01, 100.0, "start only this close to the path start, m"),
        "start_heading": K(0.5, 0.01, 3.1416,
                           "start only this close to the path's start heading (when the "
                           "heading is known), rad"),
        "max_correction_age": K(5.0, 0.1, 600.0, "RTK corrections older than this while "
                                "NTRIP is on: DEGRADED (corrections lost), s"),
    },
    "service": {
        "control_socket": K("/run/tmrctl/ctl.sock", doc="operator control socket path"),
        "telemetry_socket": K("/run/tmrctl/telemetry.sock",
                              doc="Unix datagram socket the recorder listens on"),
        "telemetry_udp": K("", doc="also forward telemetry (and the config) to HOST:PORT over "
                           "UDP: the companion recorder forwards what it logs locally"),
        "record": K(True, doc="start the MCAP recorder as a companion process"),
        "log_dir": K("/var/log/tmrctl", doc="where the recorder writes MCAP logs (the unit's "
                     "LogsDirectory=)"),
        "rotate_mb": K(512.0, 1.0, 100000.0, "rotate MCAP logs at this size, MiB"),
        "realtime": K(True, doc="try SCHED_FIFO + mlockall for the control thread"),
        "rt_priority": K(80, 1, 99, "SCHED_FIFO priority of the control thread"),
        "cpu_latency_us": K(0, -1, 100000, "with realtime: hold this CPU wake-up latency "
                            "request (/dev/cpu_dma_latency) while the loop runs, us; 0: "
                            "idle CPUs poll, not halt (prompt, cache-warm ticks, more "
                            "power); -1: no request (none in lockstep either)"),
        "cpu": K(-1, -1, 1023, "pin the service process to this CPU (-1: no pinning)"),
        "recorder_cpu": K(-1, -1, 1023,
                          "pin the companion recorder to this CPU (-1: no pinning)"),
        "status_period": K(1.0, 0.05, 60.0, "timing snapshot / sd_notify STATUS period, s"),
        "lockstep_socket": K("", doc="HIL lockstep: take ticks from this socket"),
        "autostart": K("", doc="arm and start this trajectory by itself (HIL demo); "
                       "the word arm: arm only"),
        "trajectory_dir": K("/var/lib/tmrctl/trajectories",
                            doc="start loads trajectory files only from under this "
                                "directory (empty: built-in paths only)"),
        "autostart_approach": K(False, doc="autostart with --approach: drive to the "
                                "trajectory's start first"),
        "log_raw": K(True, doc="log the raw device traffic (PLC blocks, CAN, NMEA)"),
        "summary_file": K("", doc="write timing, stops and events here as JSON at exit"),
        "log_level": K("info", choices=("debug", "info", "warning", "error"),
                       doc="stderr (journald) log level"),
        "require_recording": K(True, doc="refuse arm and start while nothing records"),
    },
    "record": {
        "min_free_mb": K(64.0, 0.0, 1e6, "the recorder keeps this much of the disk free: "
                         "below it it closes the log (summary written) and stops, MiB"),
        "keep_mb": K(0.0, 0.0, 1e9, "keep the logs of service.log_dir to this total by "
                     "deleting the oldest (dashcam; 0: keep all), MiB"),
        "idle_raw_decimation": K(10, 1, 1000, "while DISARMED, log the raw device "
                                 "traffic every Nth tick only (1: every tick)"),
    },
    "commission": {
        "jog_speed": K(0.3, 0.01, 2.0, "jog: highest track speed, m/s"),
        "deadman_s": K(0.3, 0.02, 5.0, "jog: a command not refreshed this long stops, s"),
        "test_torque": K(1.0, 0.05, 100.0, "encoder check and torque test: torque, N m"),
        "test_s": K(1.0, 0.05, 30.0, "encoder check and torque test: drive time, s"),
        "standstill_speed": K(0.01, 0.001, 1.0, "commissioning: standstill below this "
                              "track speed, m/s"),
        "standstill_hold_s": K(0.2, 0.0, 5.0, "standstill held this long, then the "
                               "brakes, s"),
        "timeout_s": K(15.0, 1.0, 600.0, "a check or test that runs longer stops, s"),
    },
    "bench": {
        "plc_port": K(0, 0, 65535, "HIL bench: PLC emulator port (0: ephemeral); fixed, a "
                      "restarted bench comes back where it was"),
        "can_port": K(0, 0, 65535, "HIL bench: udp_multicast CAN port (0: ephemeral)"),
        "gnss_link": K("", doc="HIL bench: a fixed path (symlink) to the GNSS pty; empty: "
                       "workdir/gnss"),
        "pty_group": K("", doc="HIL bench: group of the GNSS pty (the service user's group; "
                       "empty: unchanged)"),
        "pty_mode": K("0660", doc="HIL bench: file mode of the GNSS pty, octal"),
    },
    "trajectory": {
        "circle_radius": K(2.0, 0.2, 1000.0, "circle radius, m"),
        "speed": K(1.0, 0.05, 5.0, "speed of circle / line / waypoint paths, m/s"),
        "line_length": K(30.0, 0.5, 10000.0, "straight line length, m"),
        "ramp_s": K(4.0, 0.0, 60.0, "soft start: time-scaling ramp from standstill to the "
                    "path's speed, s (0: the paper's step start); the service always, "
                    "tmrctl sim with sim.soft_start"),
        "precision": K(0.0, 0.0, 1.0, "rounding of a CSV path's coordinates, m "
                       "(0: detected from the values)"),
        "approach_speed": K(0.3, 0.05, 2.0, "start --approach: speed of the path to the "
                            "start, m/s"),
        "approach_accel": K(0.3, 0.05, 5.0, "start --approach: acceleration from and to "
                            "standstill, m/s^2"),
        "approach_max_curvature": K(2.5, 0.1, 20.0, "start --approach: largest curvature "
                                    "of the path to the start, 1/m"),
    },
}


def defaults() -> dict[str, dict[str, Any]]:
    """A fresh nested dict of every default value."""
    return {s: {k: (list(v.default) if isinstance(v.default, list) else v.default)
                for k, v in keys.items()} for s, keys in SCHEMA.items()}


def toml_value(value: Any) -> str:
    """A config value as TOML (true/false, quoted strings, numbers, lists of numbers)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # JSON string escapes are valid TOML
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(int(value))


def to_toml(cfg: Config | Mapping[str, Mapping[str, Any]] | None = None, header: str = "",
            comments: bool = True) -> str:
    """A config (default: every default) as a TOML document ``load`` takes back as it is;
    with ``comments`` each key carries its allowed values and meaning. A mapping may hold
    only some sections and keys (only those are written)."""
    cfg = defaults() if cfg is None else as_dict(cfg) if isinstance(cfg, Config) else cfg
    lines = [f"# {header}", ""] if header else []
    for section, keys in SCHEMA.items():
        if section not in cfg:
            continue
        lines.append(f"[{section}]")
        for name, spec in keys.items():
            if name not in cfg[section]:
                continue
            text = f"{name} = {toml_value(cfg[section][name])}"
            if comments:
                text = f"{text:40} # {spec.allowed()}; {spec.doc}"
            lines.append(text)
        lines.append("")
    return "\n".join(lines)


def _coerce(section: str, key: str, spec: Key, value: Any, problems: list[str]) -> Any:
    name = f"{section}.{key}"
    want = spec.kind()
    if want is bool:
        if isinstance(value, bool):
            return value
        problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
        return spec.default
    if want is list:
        ok = (isinstance(value, list) and len(value) == spec.length
              and all(isinstance(x, int | float) and not isinstance(x, bool)
                      and math.isfinite(x) for x in value))
        if not ok:
            problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
            return list(spec.default)
        return [float(x) for x in value]
    if want is str:
        if not isinstance(value, str):
            problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
            return spec.default
        if any(ord(c) < 32 or ord(c) == 127 for c in value):  # paths, hosts, names: never
            problems.append(f"{name}: got {_show(value)}; control characters are not allowed")
            return spec.default
        if spec.choices is not None and value not in spec.choices:
            problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
            return spec.default
        return value
    # numbers
    if isinstance(value, bool) or not isinstance(value, int | float):
        problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
        return spec.default
    if want is int and isinstance(value, float):
        if not value.is_integer():
            problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
            return spec.default
        value = int(value)
    if isinstance(value, float) and not math.isfinite(value):
        problems.append(f"{name}: got {_show(value)} (not a finite number); allowed: "
                        f"{spec.allowed()}")
        return spec.default
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        problems.append(f"{name}: got {_show(value)}; allowed: {spec.allowed()}")
        return spec.default
    return float(value) if want is float else int(value)


MAX_TOML_BYTES = 1 << 20  # a config is a few kB; this bounds the parser's work


def parse_toml(data: bytes, origin: str) -> dict[str, Any]:
    """A TOML document from bytes; any malformed input raises ValueError with one line
    naming ``origin`` and the problem (never the parser's traceback)."""
    if len(data) > MAX_TOML_BYTES:
        raise ValueError(f"{origin}: {len(data)} bytes; a TOML file of at most "
                         f"{MAX_TOML_BYTES} bytes is allowed")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ValueError(f"{origin}: not a UTF-8 text file (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{origin}: cannot read TOML: {e}") from None
    except RecursionError:
        raise ValueError(f"{origin}: cannot read TOML: nested too deeply") from None
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise ValueError(f"{origin}: cannot read TOML: {str(e).split(';')[0]}") from None


def read_bounded(path: str | Path, limit: int) -> bytes:
    """At most ``limit`` bytes of ``path``. A FIFO or a socket is refused (OSError) rather
    than waited on: it is opened without blocking; a device such as /dev/null is read."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(f.fileno()).st_mode
        if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if stat.S_ISDIR(mode):
            raise OSError(errno.EISDIR, "is a directory", str(path))
        return f.read(limit)


def _show(value: Any) -> str:
    """repr(value), cut short: a problem line never carries a whole hostile value."""
    r = repr(value)
    return r if len(r) <= 80 else r[:60] + f"... ({len(r)} characters)"


def parse_value(text: str) -> Any:
    """Parse the right-hand side of ``--set key=value`` as a TOML value (bare words: strings)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (ValueError, RecursionError):  # TOMLDecodeError, or a 4300+ digit integer
        return text


def merge(cfg: dict[str, dict[str, Any]], data: Mapping[str, Any], origin: str,
          problems: list[str], sections: Iterable[str] | None = None) -> None:
    """Merge a parsed TOML document into ``cfg``, validating every key."""
    allowed = set(sections) if sections is not None else set(SCHEMA)
    for section, body in data.items():
        if section not in SCHEMA or section not in allowed:
            problems.append(f"{origin}: unknown section [{section}]; allowed: "
                            + ", ".join(sorted(allowed)))
            continue
        if not isinstance(body, Mapping):
            problems.append(f"{origin}: [{section}] must be a table")
            continue
        for key, value in body.items():
            spec = SCHEMA[section].get(key)
            if spec is None and isinstance(value, Mapping) and f"{section}.{key}" in SCHEMA:
                merge(cfg, {f"{section}.{key}": value}, origin, problems)  # [gnss.ntrip]
                continue
            if spec is None:
                problems.append(f"{origin}: unknown key {section}.{key}; known keys: "
                                + ", ".join(SCHEMA[section]))
                continue
            cfg[section][key] = _coerce(section, key, spec, value, problems)


def read_toml(path: str | Path, problems: list[str]) -> dict[str, Any]:
    """Read a TOML file; a missing or malformed file becomes a problem line."""
    try:
        return parse_toml(read_bounded(path, MAX_TOML_BYTES + 1), str(path))
    except FileNotFoundError:
        problems.append(f"{path}: no such file")
    except OSError as e:
        problems.append(f"{path}: cannot read: {e.strerror or e}")
    except ValueError as e:
        problems.append(str(e))
    return {}


def apply_set(cfg: dict[str, dict[str, Any]], assignment: str, problems: list[str]) -> None:
    """Apply one ``section.key=value`` override."""
    if "=" not in assignment:
        problems.append(f"--set {assignment!r}: expected section.key=value")
        return
    path, text = assignment.split("=", 1)
    if "." not in path:
        problems.append(f"--set {assignment!r}: expected section.key=value")
        return
    section, key = path.strip().rsplit(".", 1)  # gnss.ntrip.host: section gnss.ntrip
    merge(cfg, {section: {key: parse_value(text.strip())}}, "--set", problems)


def address_problems(cfg: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Values that are strings to the schema but have a form the service parses later:
    refused here so that ``config check`` refuses what ``run`` would."""
    udp = cfg["service"]["telemetry_udp"]
    if udp:
        host, sep, port = udp.rpartition(":")
        if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            return [f"service.telemetry_udp: got {_show(udp)}; allowed: HOST:PORT with a "
                    "port in [1, 65535], or \"\" for none"]
    return []


def load(config_file: str | Path | None = None, robot_file: str | Path | None = None,
         overrides: Iterable[str] = (),
         base: Config | Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Build and validate a configuration; raise ConfigError listing every problem."""
    problems: list[str] = []
    cfg = defaults()
    if isinstance(base, Config):
        cfg = as_dict(base)
    elif base:
        merge(cfg, base, "defaults", problems)
    if robot_file is not None:
        data = read_toml(robot_file, problems)
        if data and "robot" not in data:
            data = {"robot": data}
        merge(cfg, data, str(robot_file), problems, sections=("robot",))
    if config_file is not None:
        merge(cfg, read_toml(config_file, problems), str(config_file), problems)
    for assignment in overrides:
        apply_set(cfg, assignment, problems)
    return _validated(cfg, problems)


def from_dict(data: Mapping[str, Mapping[str, Any]]) -> Config:
    """A config read back (an MCAP log's metadata, a campaign's rows, JSON): validated as a
    config file is, missing keys at their defaults; raise ConfigError."""
    return load(base=data)


def replace(cfg: Config, changes: Mapping[str, Any], origin: str = "--set") -> Config:
    """``cfg`` with ``{"section.key": value}`` changed (``gnss.ntrip.host``: section
    gnss.ntrip), re-validated with every cross-key check; raise ConfigError with the same
    problem lines as ``--set``."""
    problems: list[str] = []
    d = as_dict(cfg)
    for path, value in changes.items():
        if "." not in path:
            problems.append(f"{origin} {path!r}: expected section.key")
            continue
        name, key = path.rsplit(".", 1)
        merge(d, {name: {key: value}}, origin, problems)
    return _validated(d, problems)


def as_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """A fresh nested dict ``{section: {key: value}}`` of every key (lists for tuples):
    for MCAP metadata, JSON and TOML; ``from_dict`` takes it back."""
    out: dict[str, dict[str, Any]] = {}
    for name in SCHEMA:
        rec = getattr(cfg, _ATTR[name])
        out[name] = {k: (list(v) if isinstance(v, tuple) else v)
                     for k in SCHEMA[name] for v in (getattr(rec, k),)}
    return out


def section(cfg: Config, name: str) -> Any:
    """A section's record by its TOML name (``"gnss.ntrip"``)."""
    return getattr(cfg, _ATTR[name])


def section_kwargs(record: Any) -> dict[str, Any]:
    """A section record's keys and values, to forward as keyword arguments (as
    ``can.Bus`` forwards a backend's options)."""
    return {f.name: getattr(record, f.name) for f in fields(record)}


_ATTR = {name: name.replace(".", "_") for name in SCHEMA}


def _freeze(cfg: Mapping[str, Mapping[str, Any]]) -> Config:
    return Config(**{_ATTR[name]: SECTIONS[name](**{
        k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg[name].items()})
        for name in SCHEMA})


def _validated(cfg: dict[str, dict[str, Any]], problems: list[str]) -> Config:
    """The cross-key checks, then the frozen records; raise ConfigError on any problem."""
    c = cfg["controller"]
    if c["outer_rate"] > c["inner_rate"]:
        problems.append(f"controller.outer_rate: got {c['outer_rate']:g}; allowed: at most "
                        f"controller.inner_rate ({c['inner_rate']:g})")
    g = cfg["gnss"]
    if g["baudrate"] not in GNSS_BAUD_RATES:
        problems.append(f"gnss.baudrate: got {g['baudrate']}; allowed: one of "
                        f"{', '.join(map(str, GNSS_BAUD_RATES))}")
    if g["max_bytes_per_tick"] * c["inner_rate"] < g["baudrate"] / 10.0:
        problems.append(f"gnss.max_bytes_per_tick: got {g['max_bytes_per_tick']}; allowed: at "
                        f"least gnss.baudrate / 10 / controller.inner_rate "
                        f"({g['baudrate'] / 10.0 / c['inner_rate']:.0f} bytes), or the port's "
                        "input falls behind")
    o = cfg["observer"]
    if o["s_min"] >= o["s_max"]:
        problems.append("observer.s_min must be below observer.s_max")
    sf = cfg["safety"]
    if sf["start_distance"] > sf["tracking_error_limit"]:
        problems.append(f"safety.start_distance: got {sf['start_distance']}; allowed: at most "
                        f"safety.tracking_error_limit ({sf['tracking_error_limit']}), or a "
                        "start that far from the path trips the tracking limit in its first "
                        "tick (farther away: start --approach)")
    port = cfg["bench"]["can_port"]
    if 0 < port < 1024:  # the service's encoder.port, which the bench hands it
        problems.append(f"bench.can_port: got {port}; allowed: 0 (ephemeral) or a whole "
                        "number in [1024, 65535]")
    problems += address_problems(cfg)
    if problems:
        raise ConfigError(problems)
    return _freeze(cfg)

