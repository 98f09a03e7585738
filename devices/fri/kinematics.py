"""KUKA LBR iiwa kinematics: DH forward kinematics, geometric Jacobian, inverse kinematics.

FRI 1.x commands joint positions, so Cartesian teleoperation needs the arm's kinematics and an
IK step every send period. Both the real driver (`devices.fri`) and the simulated controller
(`sim_backends.standins.fri`) use this module, so the simulated tool and the driver agree exactly.

DH convention (standard/distal DH, `T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`), a_i = 0:

    joint        1      2      3      4      5      6      7
    d (iiwa 14)  0.360  0      0.420  0      0.400  0      0.126   m
    d (iiwa 7)   0.340  0      0.400  0      0.400  0      0.126   m
    alpha        -90    +90    +90    -90    -90    +90    0       deg

d7 = 0.126 m puts the last frame on the media flange; `tool` is an extra offset from the flange
expressed in the flange frame (e.g. a force sensor plus a probe tip). The alpha signs are
"alternating +-90 deg" as usually quoted, but with the sign pattern above (not strictly
-,+,-,+): this is the pattern whose zero pose is the upright "candle" and whose joint axes at
zero are A1 +z, A2 +y, A3 +z, A4 -y, A5 +z, A6 +y, A7 +z, the axis directions of the real
robot (KUKA's manuals and the common URDFs). A strictly alternating set flips the sign of A4
and A6 relative to the hardware, which would be dangerous on the real robot.

Limits (iiwa 14 R820 and iiwa 7 R800, from the published data sheets; CHECK THEM AGAINST THE
DATA SHEET OF YOUR ROBOT AND ITS SAFETY CONFIGURATION before commanding hardware):
position +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg (both models); maximum velocity
iiwa 14: 85, 85, 100, 75, 130, 135, 135 deg/s; iiwa 7: 98, 98, 100, 130, 140, 180, 180 deg/s.

Inverse kinematics (`IiwaKinematics.ik`): a full pose with a fixed orientation. The
teleoperation bridge only commands a position, but a force-sensing tool must keep pointing the
same way, so the driver asks for the commanded position at the orientation the tool had when
commanding started (position-only IK, `R_target=None`, is also available). The solver is a
Levenberg-Marquardt damped least squares (damping lambda = mu |e|^2 + damping, after Sugihara,
IEEE T-RO 2011), which stays well behaved at singularities and converges quadratically near a
solution; each step is accepted only if it lowers the error. Joint limits are handled as an
active set: joints sitting on a limit that the step would push further out are frozen, and
every iterate is clipped into the limits, so the answer is always within them. The one
redundant degree of freedom (the elbow's swivel) is resolved by minimum joint motion from the
start joints: the elbow stays where it is unless a limit forces it to move. When a solve from
the given start fails (a local minimum against a limit), `restarts` further attempts start
from deterministic pseudo-random joints; the driver's per-period step uses no restarts, so it
never jumps to another configuration.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

Vec3 = tuple[float, float, float]
Vector: TypeAlias = Sequence[float] | np.ndarray
"""Joint values or a point: a sequence of floats or a numpy array."""

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class IiwaModel:
    """The published kinematic data of one iiwa variant (see the module docstring)."""

    name: str
    d: tuple[float, ...]
    """DH offsets along z_(i-1), m (d7 ends at the media flange)."""
    alpha: tuple[float, ...]
    """DH twists, rad."""
    q_limit_deg: tuple[float, ...]
    """Symmetric joint position limits, deg."""
    qd_limit_deg_s: tuple[float, ...]
    """Maximum joint velocities, deg/s."""

    @property
    def q_max(self) -> np.ndarray:
        return np.array(self.q_limit_deg) * _DEG

    @property
    def q_min(self) -> np.ndarray:
        return -self.q_max

    @property
    def qd_max(self) -> np.ndarray:
        return np.array(self.qd_limit_deg_s) * _DEG


_ALPHA = tuple(a * _DEG for a in (-90.0, 90.0, 90.0, -90.0, -90.0, 90.0, 0.0))
_Q_LIMIT_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)

IIWA14 = IiwaModel(
    "iiwa14",
    (0.360, 0.0, 0.420, 0.0, 0.400, 0.0, 0.126),
    _ALPHA,
    _Q_LIMIT_DEG,
    (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0),
)
IIWA7 = IiwaModel(
    "iiwa7",
    (0.340, 0.0, 0.400, 0.0, 0.400, 0.0, 0.126),
    _ALPHA,
    _Q_LIMIT_DEG,
    (98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0),
)
MODELS: dict[str, IiwaModel] = {m.name: m for m in (IIWA14, IIWA7)}

HOME = np.array([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0]) * _DEG
"""A comfortable, non-singular start pose: elbow bent, flange pointing down."""


def get_model(model: str | IiwaModel) -> IiwaModel:
    """The model of a name ("iiwa14", "iiwa7") or the model itself."""
    if isinstance(model, IiwaModel):
        return model
    try:
        return MODELS[model]
    except KeyError:
        raise ValueError(
            f"unknown iiwa model {model!r}; choose one of {', '.join(MODELS)}"
        ) from None


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, rad, base frame) taking R to R_target.

    A proper logarithm, not the usual sum of cross products: the latter vanishes at 180 deg
    too, which would give the solver a false solution."""
    Re = R_target @ R.T
    v = np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
    s = 0.5 * math.sqrt(float(v @ v))
    c = 0.5 * (Re[0, 0] + Re[1, 1] + Re[2, 2] - 1.0)
    theta = math.atan2(s, c)
    if s > 1e-7:
        return v * (theta / (2.0 * s))
    if c > 0.0:  # theta ~ 0: first order
        return 0.5 * v
    # theta ~ pi: the axis from the diagonal, signs from the off-diagonal terms
    axis = np.sqrt(np.maximum(0.0, (np.diag(Re) + 1.0) * 0.5))
    i = int(np.argmax(axis))
    for j in range(3):
        if j != i and Re[i, j] + Re[j, i] < 0.0:
            axis[j] = -axis[j]
    return axis * (theta / float(np.linalg.norm(axis)))


@dataclass
class IKResult:
    """What `ik` found. `q` is within the joint limits even when not `converged`."""

    q: np.ndarray
    converged: bool
    position_error: float
    """|p_target - p(q)|, m."""
    orientation_error: float
    """Rotation angle between R_target and R(q), rad (0 for position-only IK)."""
    iterations: int
    attempts: int


class IiwaKinematics:
    """Forward kinematics, Jacobian and IK of one iiwa with a tool offset.

    Args:
        model: "iiwa14", "iiwa7" or an `IiwaModel`.
        tool: offset of the tool point from the flange, in the flange frame (m).
        q_min, q_max: joint position limits (rad); default the model's.
    """

    def __init__(
        self,
        model: str | IiwaModel = "iiwa14",
        tool: Vector = (0.0, 0.0, 0.0),
        q_min: Vector | None = None,
        q_max: Vector | None = None,
    ) -> None:
        self.model = get_model(model)
        self.tool = np.array(tool, dtype=float).reshape(3)
        self._tool = tuple(float(t) for t in self.tool)
        self.q_min = self.model.q_min if q_min is None else np.array(q_min, dtype=float)
        self.q_max = self.model.q_max if q_max is None else np.array(q_max, dtype=float)
        if self.q_min.shape != (7,) or self.q_max.shape != (7,) or np.any(self.q_min > self.q_max):
            raise ValueError("joint limits must be 7 values each with q_min <= q_max")
        self._d = list(self.model.d)
        self._ca = [math.cos(a) for a in self.model.alpha]
        self._sa = [math.sin(a) for a in self.model.alpha]

    # ------------------------------------------------------------------ forward kinematics

    def _frames(self, q: Vector) -> tuple[list[Vec3], list[Vec3], np.ndarray, list[float]]:
        """Joint axes z_(i-1) and their origins (base frame) for joints 1..7, the flange's R
        and the tool point, in plain float arithmetic: several times faster than numpy
        products of 4x4 matrices for seven joints, which matters at a 1 ms send period."""
        r00, r01, r02 = 1.0, 0.0, 0.0
        r10, r11, r12 = 0.0, 1.0, 0.0
        r20, r21, r22 = 0.0, 0.0, 1.0
        px = py = pz = 0.0
        axes: list[Vec3] = []
        origins: list[Vec3] = []
        d, ca_, sa_ = self._d, self._ca, self._sa
        for i in range(7):
            axes.append((r02, r12, r22))
            origins.append((px, py, pz))
            di = d[i]
            if di:
                px += di * r02
                py += di * r12
                pz += di * r22
            ct, st = math.cos(q[i]), math.sin(q[i])
            ca, sa = ca_[i], sa_[i]
            # R <- R Rz(q) Rx(alpha), Rz Rx = [[ct, -st ca, st sa], [st, ct ca, -ct sa],
            # [0, sa, ca]]
            a01, a02, a11, a12 = -st * ca, st * sa, ct * ca, -ct * sa
            r00, r01, r02 = (
                r00 * ct + r01 * st,
                r00 * a01 + r01 * a11 + r02 * sa,
                r00 * a02 + r01 * a12 + r02 * ca,
            )
            r10, r11, r12 = (
                r10 * ct + r11 * st,
                r10 * a01 + r11 * a11 + r12 * sa,
                r10 * a02 + r11 * a12 + r12 * ca,
            )
            r20, r21, r22 = (
                r20 * ct + r21 * st,
                r20 * a01 + r21 * a11 + r22 * sa,
                r20 * a02 + r21 * a12 + r22 * ca,
            )
        tx, ty, tz = self._tool
        tip = [
            px + r00 * tx + r01 * ty + r02 * tz,
            py + r10 * tx + r11 * ty + r12 * tz,
            pz + r20 * tx + r21 * ty + r22 * tz,
        ]
        R = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
        return axes, origins, R, tip

    def fk(self, q: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Tool position (m, base frame) and flange/tool orientation (3x3) at joints q (rad)."""
        _, _, R, p = self._frames(q)
        return np.array(p), R

    def position(self, q: Vector) -> np.ndarray:
        """Tool position (m, base frame)."""
        return np.array(self._frames(q)[3])

    def fk_jacobian(self, q: Vector) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tool position, orientation and the 6x7 geometric Jacobian (rows vx vy vz wx wy wz:
        column i is z_(i-1) x (p - o_(i-1)) over z_(i-1)) in one pass."""
        axes, origins, R, p = self._frames(q)
        px, py, pz = p
        rows: list[list[float]] = [[], [], [], [], [], []]
        for (zx, zy, zz), (ox, oy, oz) in zip(axes, origins, strict=True):
            dx, dy, dz = px - ox, py - oy, pz - oz
            rows[0].append(zy * dz - zz * dy)
            rows[1].append(zz * dx - zx * dz)
            rows[2].append(zx * dy - zy * dx)
            rows[3].append(zx)
            rows[4].append(zy)
            rows[5].append(zz)
        return np.array(p), R, np.array(rows)

    def jacobian(self, q: Vector) -> np.ndarray:
        """The 6x7 geometric Jacobian at the tool point."""
        return self.fk_jacobian(q)[2]

    def within_limits(self, q: Vector, tol: float = 0.0) -> bool:
        qa = np.asarray(q, dtype=float)
        return bool(np.all(qa >= self.q_min - tol) and np.all(qa <= self.q_max + tol))

    # ------------------------------------------------------------------ inverse kinematics

    def _residual(
        self, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray | None, w: float
    ) -> tuple[np.ndarray, np.ndarray, float, float]:
        p, R, J = self.fk_jacobian(q)
        ep = p_t - p
        np_ = math.sqrt(float(ep @ ep))
        if R_t is None:
            return ep, J[:3], np_, 0.0
        er = rotation_error(R_t, R)
        e = np.concatenate((ep, w * er))
        J[3:] *= w
        return e, J, np_, math.sqrt(float(er @ er))

    def _solve(
        self,
        q: np.ndarray,
        p_t: np.ndarray,
        R_t: np.ndarray | None,
        max_iter: int,
        tol: float,
        rot_tol: float,
        damping: float,
        w: float,
    ) -> tuple[np.ndarray, bool, float, float, int]:
        lo, hi = self.q_min, self.q_max
        e, J, ep, er = self._residual(q, p_t, R_t, w)
        E = float(e @ e)
        mu = 1.0
        it = 0
        while it < max_iter:
            if ep <= tol and er <= rot_tol:
                return q, True, ep, er, it
            it += 1
            g = J.T @ e
            free = ~(((q <= lo) & (g < 0.0)) | ((q >= hi) & (g > 0.0)))
            accepted = False
            while free.any():
                Jf = J[:, free]
                H = Jf.T @ Jf
                H.flat[:: H.shape[0] + 1] += mu * E + damping
                q_new = q.copy()
                q_new[free] += np.linalg.solve(H, g[free])
                clipped = (q_new < lo) | (q_new > hi)
                np.clip(q_new, lo, hi, out=q_new)
                e_new, J_new, ep_new, er_new = self._residual(q_new, p_t, R_t, w)
                E_new = float(e_new @ e_new)
                if E_new < E:
                    accepted = True
                    break
                if clipped.any():  # the clip spoilt the step: pin those joints, re-solve
                    free &= ~clipped
                    continue
                break
            if accepted:
                q, e, J, ep, er, E = q_new, e_new, J_new, ep_new, er_new, E_new
                mu = max(mu * 0.5, 1e-3)
            else:
                mu *= 8.0
                if mu > 1e8:  # no descent direction left: a local minimum against a limit
                    break
        return q, ep <= tol and er <= rot_tol, ep, er, it

    def _rzrx(self, q: np.ndarray, i: int) -> np.ndarray:
        """Rz(q) Rx(alpha_i) for an array of angles: (N, 3, 3)."""
        c, s = np.cos(q), np.sin(q)
        ca, sa = self._ca[i], self._sa[i]
        M = np.zeros(q.shape + (3, 3))
        M[..., 0, 0], M[..., 0, 1], M[..., 0, 2] = c, -s * ca, s * sa
        M[..., 1, 0], M[..., 1, 1], M[..., 1, 2] = s, c * ca, -c * sa
        M[..., 2, 1], M[..., 2, 2] = sa, ca
        return M

    def arm_angle_solutions(
        self, p_target: Vector, R_target: np.ndarray, psi: np.ndarray, q_ref: Vector = HOME
    ) -> np.ndarray:
        """All closed-form solutions of a tool pose on a grid of arm angles psi.

        The iiwa is a spherical-revolute-spherical arm: axes 1-3 meet at the shoulder S,
        axes 5-7 at the wrist W, and for a given flange pose the elbow lies on a circle around
        S-W. The arm angle psi places the elbow on that circle; the signs of q2, q4 and q6
        pick one of 8 branches. Returns an array (8, len(psi), 7); at the singular poses
        (q2 = 0, q4 = 0 or q6 = 0) the free joint is taken from q_ref.

        Used as a global fallback of `ik`: the local solver can stall against a joint limit,
        while a scan of psi always finds the in-limit solution of a reachable pose.
        """
        d = self.model.d
        d1, d3, d5, d7 = d[0], d[2], d[4], d[6]
        R = np.asarray(R_target, dtype=float)
        qr = np.asarray(q_ref, dtype=float)
        p_f = np.asarray(p_target, dtype=float) - R @ self.tool
        W = p_f - d7 * R[:, 2]
        S = np.array([0.0, 0.0, d1])
        sw = W - S
        L = float(np.linalg.norm(sw))
        psi = np.asarray(psi, dtype=float)
        out = np.full((8, len(psi), 7), np.nan)
        if L < 1e-12 or L > d3 + d5 + 1e-12 or L < abs(d3 - d5) - 1e-12:
            return out
        n = sw / L
        ref = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        a = ref - (ref @ n) * n
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        c4 = np.clip((L * L - d3 * d3 - d5 * d5) / (2.0 * d3 * d5), -1.0, 1.0)
        q4abs = math.acos(c4)
        cb = float(np.clip((d3 * d3 + L * L - d5 * d5) / (2.0 * d3 * L), -1.0, 1.0))
        sb = math.sqrt(max(0.0, 1.0 - cb * cb))
        cp, sp = np.cos(psi)[:, None], np.sin(psi)[:, None]
        u = cb * n + sb * (cp * a + sp * b)  # upper arm direction = z2
        f = W - (S + d3 * u)
        f /= np.linalg.norm(f, axis=1, keepdims=True)  # forearm direction = z4
        cr = np.cross(u, f)
        z7 = R[:, 2]
        k = 0
        for s2 in (1.0, -1.0):
            q2 = s2 * np.arccos(np.clip(u[:, 2], -1.0, 1.0))
            q1 = np.where(np.abs(np.sin(q2)) > 1e-9, np.arctan2(s2 * u[:, 1], s2 * u[:, 0]), qr[0])
            R02 = self._rzrx(q1, 0) @ self._rzrx(q2, 1)
            for s4 in (1.0, -1.0):
                q4 = np.full(len(psi), s4 * q4abs)
                s4v = math.sin(s4 * q4abs)
                if abs(s4v) > 1e-9:
                    z3 = cr / s4v
                else:  # stretched: the elbow axis is free, let psi turn it
                    z3 = -sp * a + cp * b
                v = np.einsum("nji,nj->ni", R02, z3)
                q3 = np.arctan2(v[:, 0], -v[:, 1])
                R04 = R02 @ self._rzrx(q3, 2) @ self._rzrx(q4, 3)
                w = np.einsum("nji,j->ni", R04, z7)
                for s6 in (1.0, -1.0):
                    q6 = s6 * np.arccos(np.clip(w[:, 2], -1.0, 1.0))
                    q5 = np.where(
                        np.abs(np.sin(q6)) > 1e-9, np.arctan2(s6 * w[:, 1], s6 * w[:, 0]), qr[4]
                    )
                    R06 = R04 @ self._rzrx(q5, 4) @ self._rzrx(q6, 5)
                    M = np.einsum("nji,jk->nik", R06, R)
                    q7 = np.arctan2(M[:, 1, 0], M[:, 0, 0])
                    out[k] = np.stack((q1, q2, q3, q4, q5, q6, q7), axis=1)
                    k += 1
        return out

    def _violation(self, Q: np.ndarray) -> np.ndarray:
        v: np.ndarray = (np.maximum(0.0, Q - self.q_max) + np.maximum(0.0, self.q_min - Q)).sum(
            axis=-1
        )
        return v

    def global_ik(
        self, p_target: Vector, R_target: np.ndarray, q_ref: Vector = HOME, grid: int = 360
    ) -> np.ndarray | None:
        """An in-limit closed-form solution of a full pose near q_ref, or None if the pose
        is out of reach (or only reachable outside the limits, then the least violating one
        is returned clipped). Scans the arm angle on `grid` points in all 8 branches; when no
        grid point is within the limits, refines the least violating arm angle of each branch
        by golden-section search (a pose reachable only at a limit has an isolated solution).
        """
        qr = np.asarray(q_ref, dtype=float)
        psi = np.linspace(-math.pi, math.pi, grid, endpoint=False)
        Q = self.arm_angle_solutions(p_target, R_target, psi, qr)
        if np.isnan(Q).all():
            return None
        V = self._violation(Q)
        V = np.where(np.isnan(V), np.inf, V)
        feasible = V <= 0.0
        if feasible.any():
            D = np.where(feasible, ((Q - qr) ** 2).sum(axis=-1), np.inf)
            i, j = (int(x) for x in np.unravel_index(int(np.argmin(D)), D.shape))
            q_best: np.ndarray = Q[i, j].copy()
            return q_best
        step = 2.0 * math.pi / grid
        best_v = math.inf
        best_q: np.ndarray | None = None
        g = (math.sqrt(5.0) - 1.0) / 2.0
        for br in range(8):
            j = int(np.argmin(V[br]))
            if not np.isfinite(V[br, j]):
                continue

            def viol(x: float, br: int = br) -> float:
                q = self.arm_angle_solutions(p_target, R_target, np.array([x]), qr)[br, 0]
                v = float(self._violation(q))
                return math.inf if math.isnan(v) else v

            lo_, hi_ = psi[j] - step, psi[j] + step
            x1, x2 = hi_ - g * (hi_ - lo_), lo_ + g * (hi_ - lo_)
            f1, f2 = viol(x1), viol(x2)
            for _ in range(60):
                if f1 < f2:
                    hi_, x2, f2 = x2, x1, f1
                    x1 = hi_ - g * (hi_ - lo_)
                    f1 = viol(x1)
                else:
                    lo_, x1, f1 = x1, x2, f2
                    x2 = lo_ + g * (hi_ - lo_)
                    f2 = viol(x2)
            x = 0.5 * (lo_ + hi_)
            v = viol(x)
            if v < best_v:
                best_v = v
                best_q = self.arm_angle_solutions(p_target, R_target, np.array([x]), qr)[br, 0]
        if best_q is None:
            return None
        clipped: np.ndarray = np.clip(best_q, self.q_min, self.q_max)
        return clipped

    def _starts(
        self, q0: np.ndarray, p_t: np.ndarray, R_t: np.ndarray | None, restarts: int, seed: int
    ) -> Iterator[np.ndarray]:
        """Start joints for `ik`, lazily: q0; then closed-form solutions near q0 (of the
        requested pose, or for a position only of two candidate orientations: the current
        one and the tool axis pointing away from the shoulder, the orientation of longest
        reach, which rescues targets near the workspace's outer boundary where the local
        solver crawls); then pseudo-random joints."""
        yield q0
        n = 0
        if restarts <= 0:
            return
        if R_t is not None:
            candidates = [R_t]
        else:
            _, R0 = self.fk(q0)
            radial = p_t - np.array([0.0, 0.0, self.model.d[0]])
            candidates = [R0]
            if float(radial @ radial) > 1e-12:
                z = radial / np.linalg.norm(radial)
                x = R0[:, 0] - (R0[:, 0] @ z) * z
                if float(x @ x) < 1e-12:
                    x = R0[:, 1] - (R0[:, 1] @ z) * z
                x /= np.linalg.norm(x)
                candidates.append(np.column_stack((x, np.cross(z, x), z)))
        for R in candidates:
            q_g = self.global_ik(p_t, R, q0)
            if q_g is None or (R_t is None and np.linalg.norm(self.position(q_g) - p_t) > 1e-6):
                continue
            yield q_g
            n += 1
            if n >= restarts:
                return
        rng = np.random.default_rng(seed)
        while n < restarts:
            n += 1
            yield rng.uniform(self.q_min, self.q_max)

    def ik(
        self,
        p_target: Vector,
        q0: Vector,
        R_target: np.ndarray | None = None,
        *,
        max_iter: int = 100,
        tol: float = 1e-9,
        rot_tol: float = 1e-9,
        damping: float = 1e-12,
        restarts: int = 8,
        seed: int = 0,
        rot_weight: float = 0.5,
    ) -> IKResult:
        """Joints within the limits that put the tool at p_target (and, if given, the tool
        frame at orientation R_target), starting from q0.

        Args:
            p_target: tool position (m, base frame).
            q0: start joints (rad); clipped into the limits first.
            R_target: 3x3 orientation to keep; None solves for the position only.
            max_iter: iterations per attempt.
            tol, rot_tol: convergence thresholds (m, rad).
            damping: the constant part of the LM damping (m^2); larger is smoother near
                singularities but slower to converge.
            restarts: further attempts when the solve from q0 does not converge: first from
                closed-form solutions of `global_ik` near q0 (see `_starts`), then from
                pseudo-random joints (seeded by `seed`). 0 keeps the answer near q0.
            rot_weight: metres per radian when weighing the orientation error.

        Returns the best attempt; check `converged`.
        """
        p_t = np.array(p_target, dtype=float).reshape(3)
        R_t = None if R_target is None else np.asarray(R_target, dtype=float).reshape(3, 3)
        q = np.clip(np.array(q0, dtype=float).reshape(7), self.q_min, self.q_max)
        best: tuple[float, np.ndarray, bool, float, float] | None = None
        total = 0
        attempt = 0
        for q_s0 in self._starts(q, p_t, R_t, restarts, seed):
            attempt += 1
            q_s, ok, ep, er, it = self._solve(
                q_s0, p_t, R_t, max_iter, tol, rot_tol, damping, rot_weight
            )
            total += it
            score = ep + rot_weight * er
            if best is None or ok or score < best[0]:
                best = (score, q_s, ok, ep, er)
            if ok:
                break
        assert best is not None
        _, q_s, ok, ep, er = best
        return IKResult(q_s, ok, ep, er, total, attempt)
