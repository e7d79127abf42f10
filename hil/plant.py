"""Simulated robot plants.

``TerrainPlant``: slip emerges from Wong/Janosi shear traction with one relaxation state
per track; rolling resistance (eq 10), turning resistance with the ICR offset (eqs 2, 8,
12), hull dynamics (eq 9), track spin (eq 13), drive torque lag and torque limit; all as
corrected in docs/model.md.

``PrescribedSlipPlant``: the paper's Fig 7 test. The track speeds are tied to the sprocket
speeds by a prescribed slip s_i(t) (eq 3); the hull and track dynamics are solved together
under that constraint.

Both step with a semi-implicit (symplectic) Euler scheme at the plant rate (>= 1 kHz);
the stiff terms (shear relaxation, turning resistance) are integrated implicitly.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from tmrctl.firmware.control.robot import G, RobotParams, icr_offset
from tmrctl.hil.slipexpr import SlipFunction, slip_function  # noqa: F401 (re-exported)
from tmrctl.hil.terrain import Terrain

V_ROLL = 0.02  # m/s, regularisation of the rolling resistance sign
V_TURN = 0.1  # m/s, regularisation of the turning resistance near standstill


def janosi(j: float, K: float) -> float:
    """Janosi-Hanamoto shear share 1 - K/j (1 - exp(-j/K)), odd in j."""
    x = abs(j) / K
    g = x * (0.5 - x / 6.0) if x < 1e-4 else 1.0 - (1.0 - math.exp(-x)) / x
    return g if j >= 0.0 else -g


def turning_resistance(w: float, v_x: float, eps: float, p: RobotParams, mu_t: float
                       ) -> float:
    """Eq 12 (sign fixed) with Nikitin's radius-dependent mu_t(R), as M_r = c * w; returns c.

    M_r = mu_t(R) m g (L^2 - 4 eps^2) sgn(w) / (4 L), mu_t(R) = mu_t / (0.925 + 0.15 R / b),
    R = |v_x / w|; written as c * w it is continuous through w = 0.
    """
    L = p.L
    return (mu_t * p.m * G * (L * L - 4.0 * eps * eps) / (4.0 * L)
            / (0.925 * abs(w) + 0.15 * (abs(v_x) + V_TURN) / p.b))


def lateral_velocity(v_y: float, v_y_grip: float, v_x: float, w: float, mu_t: float,
                     dt: float) -> float:
    """Eq 9 row 2, m (v_y' + w v_x) = F_y, with the lateral friction limited to mu_t m g.

    While the tracks grip, F_y holds the quasi-static side slip of eqs 2 and 8
    (v_y = -w eps); once the centripetal demand v_x |w| reaches mu_t g (eps would pass
    L/2) the friction saturates and the hull skids sideways out of the turn,
    v_y' = mu_t g sgn(w v_x) - w v_x; it grips again once the demand falls below."""
    demand = w * v_x  # the centripetal acceleration the tracks must supply
    lim = mu_t * G
    if -lim < demand < lim:
        return v_y_grip
    return v_y + dt * ((lim if demand > 0.0 else -lim) - demand)


class Plant(ABC):
    """State shared by the plants; units SI, world frame ENU, body frame REP-103."""

    def __init__(self, p: RobotParams, x: float = 0.0, y: float = 0.0, phi: float = 0.0
                 ) -> None:
        self.p = p
        self.x, self.y, self.phi = x, y, phi
        self.v_x = self.v_y = self.w = 0.0
        self.w_l = self.w_r = 0.0  # sprocket speeds, rad/s
        self.theta_l = self.theta_r = 0.0  # sprocket angles, rad
        self.T_l = self.T_r = 0.0  # torque delivered by the drives (after lag), N m
        self.s_l = self.s_r = 0.0  # true longitudinal slip
        self.F_l = self.F_r = 0.0  # traction forces, N
        self.t = 0.0
        # holding brakes on both sprockets (set by the bench from the PLC's brake output;
        # spring-applied: engaged unless released). The terrain plant models them.
        self.brake = False
        self.brake_torque = 20.0  # N m per sprocket, the most the brake holds

    def _lag(self, dt: float, T_l: float, T_r: float) -> None:
        tm = self.p.torque_max
        T_l = tm if T_l > tm else (-tm if T_l < -tm else T_l)
        T_r = tm if T_r > tm else (-tm if T_r < -tm else T_r)
        tau = self.p.torque_lag
        a = 1.0 - math.exp(-dt / tau) if tau > 0.0 else 1.0
        self.T_l += a * (T_l - self.T_l)
        self.T_r += a * (T_r - self.T_r)

    def _slip(self, v_l: float, v_r: float) -> None:
        r = self.p.r
        ul, ur = r * self.w_l, r * self.w_r
        self.s_l = 1.0 - v_l / ul if abs(ul) > 0.05 else 0.0
        self.s_r = 1.0 - v_r / ur if abs(ur) > 0.05 else 0.0

    def _pose(self, dt: float) -> None:
        c, s = math.cos(self.phi), math.sin(self.phi)
        self.x += (self.v_x * c - self.v_y * s) * dt
        self.y += (self.v_x * s + self.v_y * c) * dt
        ph = self.phi + self.w * dt
        self.phi = ph - 2.0 * math.pi * math.floor((ph + math.pi) / (2.0 * math.pi))
        self.theta_l += self.w_l * dt
        self.theta_r += self.w_r * dt
        self.t += dt

    @abstractmethod
    def step(self, dt: float, T_l: float, T_r: float) -> None:
        """Advance by dt under commanded torques (N m)."""


def braked(w_free: float, dw_max: float) -> float:
    """A sprocket speed after a holding brake of at most ``dw_max`` (rad/s this step):
    implicit Coulomb friction, so a sprocket the brake can stop sticks at exactly zero."""
    if w_free > dw_max:
        return w_free - dw_max
    if w_free < -dw_max:
        return w_free + dw_max
    return 0.0


class TerrainPlant(Plant):
    """Slip from shear traction: the physically honest plant.

    On a grade (``terrain.slope``, rising toward world +x) the hull feels gravity's
    component along its heading, -m g sin(atan(slope)) cos(phi), and the normal load is
    m g cos(atan(slope)); the lateral component is left out (the lateral balance is
    quasi-static, eq 8). With :attr:`brake` set the sprockets are held by up to
    :attr:`brake_torque` each."""

    def __init__(self, p: RobotParams, terrain: Terrain, sigma: float = 0.1, x: float = 0.0,
                 y: float = 0.0, phi: float = 0.0) -> None:
        super().__init__(p, x, y, phi)
        self.terrain = terrain
        self.sigma = sigma
        self.z_l = self.z_r = 0.0  # shear states, m (steady state: sigma * slip)

    def step(self, dt: float, T_l: float, T_r: float) -> None:
        """Advance by dt under commanded torques (limited and lagged by the drives)."""
        p, ter = self.p, self.terrain
        self._lag(dt, T_l, T_r)
        grade = ter.slope
        cos_a = 1.0 / math.sqrt(1.0 + grade * grade)
        N = 0.5 * p.m * G * cos_a  # load per track (Assumption 1)
        muN = ter.mu * N
        jf = p.L / self.sigma
        F_l = muN * janosi(self.z_l * jf, ter.K)
        F_r = muN * janosi(self.z_r * jf, ter.K)
        self.F_l, self.F_r = F_l, F_r
        r, J = p.r, p.J
        # eq 13 (corrected): J w' = T - r F - mu_w w
        w_l = self.w_l + dt * (self.T_l - r * F_l - p.mu_w * self.w_l) / J
        w_r = self.w_r + dt * (self.T_r - r * F_r - p.mu_w * self.w_r) / J
        if self.brake:
            dw = dt * self.brake_torque / J
            w_l, w_r = braked(w_l, dw), braked(w_r, dw)
        self.w_l, self.w_r = w_l, w_r
        hb = 0.5 * p.b
        v_l = self.v_x - hb * self.w
        v_r = self.v_x + hb * self.w
        rr = ter.mu_roll * N  # eq 10
        R_l = rr * math.tanh(v_l / V_ROLL)
        R_r = rr * math.tanh(v_r / V_ROLL)
        # eq 9 (corrected): hull in the body frame; the rolling resistances also turn the
        # hull, (b/2)(R_l - R_r), which matters when the inner track reverses
        g_along = G * grade * cos_a * math.cos(self.phi)  # g sin(alpha) cos(phi)
        self.v_x += dt * ((F_l + F_r - R_l - R_r) / p.m - g_along + self.w * self.v_y)
        eps = icr_offset(self.v_x, self.w, p.L, ter.mu_t)
        c = turning_resistance(self.w, self.v_x, eps, p, ter.mu_t)
        self.w = ((self.w + dt * hb * (F_r - F_l + R_l - R_r) / p.Iz)
                  / (1.0 + dt * c / p.Iz))
        eps = icr_offset(self.v_x, self.w, p.L, ter.mu_t)
        self.v_y = lateral_velocity(self.v_y, -self.w * eps, self.v_x, self.w, ter.mu_t, dt)
        v_l = self.v_x - hb * self.w
        v_r = self.v_x + hb * self.w
        # shear relaxation, implicit in its decay term
        ul, ur = r * self.w_l, r * self.w_r
        sg = self.sigma
        self.z_l = (self.z_l + dt * (ul - v_l)) / (1.0 + dt * max(abs(ul), abs(v_l)) / sg)
        self.z_r = (self.z_r + dt * (ur - v_r)) / (1.0 + dt * max(abs(ur), abs(v_r)) / sg)
        self._slip(v_l, v_r)
        self._pose(dt)


class PrescribedSlipPlant(Plant):
    """The paper's Fig 7 test: slip imposed kinematically, s_i = f_i(t) (eq 3)."""

    def __init__(self, p: RobotParams, terrain: Terrain, slip_l: SlipFunction,
                 slip_r: SlipFunction, x: float = 0.0, y: float = 0.0, phi: float = 0.0
                 ) -> None:
        super().__init__(p, x, y, phi)
        self.terrain = terrain
        self.fl, self.fr = slip_l, slip_r
        self.s_l, self.s_r = slip_l(0.0), slip_r(0.0)

    def step(self, dt: float, T_l: float, T_r: float) -> None:
        """Advance by dt: solve track + hull dynamics under v_i = r w_i (1 - s_i(t))."""
        p, ter = self.p, self.terrain
        self._lag(dt, T_l, T_r)
        t, h = self.t, 1e-4
        sl, sr = self.fl(t), self.fr(t)
        dsl = (self.fl(t + h) - self.fl(t - h)) / (2 * h)
        dsr = (self.fr(t + h) - self.fr(t - h)) / (2 * h)
        r, J, m, Iz, hb = p.r, p.J, p.m, p.Iz, 0.5 * p.b
        wl, wr, w = self.w_l, self.w_r, self.w
        N = 0.5 * m * G
        v_l, v_r = r * wl * (1 - sl), r * wr * (1 - sr)
        R_l = ter.mu_roll * N * math.tanh(v_l / V_ROLL)
        R_r = ter.mu_roll * N * math.tanh(v_r / V_ROLL)
        R = R_l + R_r
        eps = icr_offset(self.v_x, w, p.L, ter.mu_t)
        Mr = turning_resistance(w, self.v_x, eps, p, ter.mu_t) * w
        # hull: v_x' = A - Bc (wl' + wr'), w' = C - D (wr' - wl'), with F_i from eq 13
        A = (self.T_l + self.T_r - p.mu_w * (wl + wr)) / (m * r) - R / m + w * self.v_y
        Bc = J / (m * r)
        C = (hb * (self.T_r - self.T_l - p.mu_w * (wr - wl)) / (r * Iz) - Mr / Iz
             + hb * (R_l - R_r) / Iz)
        D = hb * J / (r * Iz)
        cl, cr = r * (1 - sl), r * (1 - sr)
        a11, a12 = cl + Bc + hb * D, Bc - hb * D
        a21, a22 = Bc - hb * D, cr + Bc + hb * D
        b1 = A - hb * C + r * dsl * wl
        b2 = A + hb * C + r * dsr * wr
        det = a11 * a22 - a12 * a21
        dwl = (b1 * a22 - a12 * b2) / det
        dwr = (a11 * b2 - a21 * b1) / det
        self.F_l = (self.T_l - p.mu_w * wl - J * dwl) / r
        self.F_r = (self.T_r - p.mu_w * wr - J * dwr) / r
        self.w_l = wl + dt * dwl
        self.w_r = wr + dt * dwr
        t1 = t + dt
        sl, sr = self.fl(t1), self.fr(t1)
        v_l, v_r = r * self.w_l * (1 - sl), r * self.w_r * (1 - sr)
        self.v_x = 0.5 * (v_l + v_r)
        self.w = (v_r - v_l) / p.b
        self.v_y = lateral_velocity(self.v_y, -self.w * icr_offset(self.v_x, self.w, p.L,
                                                                   ter.mu_t),
                                    self.v_x, self.w, ter.mu_t, dt)
        self.s_l, self.s_r = sl, sr
        self._pose(dt)


class LiftedPlant(Plant):
    """The robot on stands, tracks off the ground (commissioning's torque test): each
    sprocket spins free, J w' = T - mu_w w - T_c tanh(10 w) (eq 13 without traction, plus
    the drivetrain's dry friction T_c, 0 unless set); the hull stands."""

    def __init__(self, p: RobotParams, terrain: Terrain, x: float = 0.0, y: float = 0.0,
                 phi: float = 0.0, coulomb: float = 0.0) -> None:
        super().__init__(p, x, y, phi)
        self.terrain = terrain
        self.coulomb = coulomb  # N m: the drivetrain's dry friction (smoothed at 0.1 rad/s)

    def step(self, dt: float, T_l: float, T_r: float) -> None:
        p, c = self.p, self.coulomb
        self._lag(dt, T_l, T_r)
        self.w_l += dt * (self.T_l - p.mu_w * self.w_l - c * math.tanh(10.0 * self.w_l)) / p.J
        self.w_r += dt * (self.T_r - p.mu_w * self.w_r - c * math.tanh(10.0 * self.w_r)) / p.J
        self.v_x = self.v_y = self.w = 0.0
        self.s_l = self.s_r = 0.0
        self._pose(dt)
